"""The figures of ``docs/`` that the code draws: ``sign_convention.png`` (docs/robot.md,
:func:`~step_viability.report.stick.sign_convention_figure`).

    python -m step_viability.report.docs_figures [--out docs/figures]   (make docs-figures)

Each is written with :func:`~step_viability.report.figures.save_png`, so an unchanged
drawing gives the committed bytes.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from step_viability.report.figures import save_png
from step_viability.report.stick import sign_convention_figure
from step_viability.robot.model import build_model

DOCS_FIGURES = Path("docs") / "figures"


def write_docs_figures(directory: Path) -> list[Path]:
    """Draw every figure of ``docs/`` into ``directory``; returns the files written."""
    path = directory / "sign_convention.png"
    save_png(sign_convention_figure(build_model()), path)
    return [path]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DOCS_FIGURES, help="the directory")
    for path in write_docs_figures(parser.parse_args(argv).out):
        print(path)


if __name__ == "__main__":
    main()
