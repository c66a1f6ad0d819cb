"""``python -m models``: the science layer's command line."""

from models.cli import main

if __name__ == "__main__":
    main()
