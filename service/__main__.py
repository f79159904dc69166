"""`python -m service ...` = the `tolfarm` command (what `tolfarm up` and the tests spawn).

Not `python -m service.cli`: that would run cli.py as `__main__`, a second copy of the module whose
CliError is not the one the sub-command modules raise."""
import sys

from service.cli import main

sys.exit(main())
