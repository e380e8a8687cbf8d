"""``python -m xsim``: the same entry point as the ``xsim`` console script."""

from .cli.main import main

if __name__ == "__main__":  # not when a spawned helper process imports it
    main()
