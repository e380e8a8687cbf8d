"""``xsim docs``: the figure tables of README.md and docs/ from the JSON under reports/."""

from __future__ import annotations

from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def docs(
        check: Annotated[bool, typer.Option("--check", help="write nothing; exit 1 when a committed table "
                                                            "differs from its data")] = False,
    ) -> None:
        """Write every figure table of README.md and docs/ from its data files under reports/."""
        from ..studies.docs import main

        code = main(["--check"] if check else [])
        if code:
            raise typer.Exit(code)
