"""``python -m xsim``: the same entry point as the ``xsim`` console script."""

from .cli.main import main

main()
