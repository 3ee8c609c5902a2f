"""``python -m ballplate``: the command line."""

from ballplate.cli import main

if __name__ == "__main__":
    main(prog_name="ballplate")
