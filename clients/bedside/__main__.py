"""``python -m clients.bedside``: the bedside terminal program."""

from clients.bedside.cli import app

if __name__ == "__main__":
    app()
