"""`python -m atrgen` is the `atrgen` command (for an environment whose scripts are not on PATH)."""

from atrgen.cli import main

main()
