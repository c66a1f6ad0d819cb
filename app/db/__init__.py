"""Storage: engine (SQLite pragmas), tables and repositories (every query lives in repositories.py)."""
