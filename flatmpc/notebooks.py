"""Execute the notebooks that reproduce the paper: ``python -m flatmpc.notebooks [--out DIR]``.

The notebooks in ``notebooks/`` are committed without outputs. This module runs each one with
nbclient on an ipykernel started from the running interpreter (``sys.executable``, not whatever
``python`` is on ``PATH``), with the notebook's own folder as working directory, and writes the
executed copy, figures included, to ``build/notebooks/`` (git-ignored) so that it opens with its
figures. A notebook whose cell fails is still written (up to the failing cell) and makes the
command exit with status 1.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flatmpc.errors import NotebookError

log = logging.getLogger("flatmpc.notebooks")  # also under ``python -m``

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = ROOT / "notebooks"
DEFAULT_OUT = ROOT / "build" / "notebooks"
KERNEL_NAME = "flatmpc-current-python"
CELL_TIMEOUT_S = 300
"""Upper bound for one cell, s; each notebook as a whole is meant to take well under a minute."""


@dataclass(frozen=True)
class NotebookRun:
    """The outcome of executing one notebook.

    Attributes:
        source: the committed notebook.
        output: the executed copy (written even when a cell failed).
        seconds: wall-clock execution time, s.
        images: number of ``image/png`` outputs in the executed copy.
        error: the failing cell's error (name and message), or None.
    """

    source: Path
    output: Path
    seconds: float
    images: int
    error: str | None

    @property
    def ok(self) -> bool:
        return self.error is None


def find_notebooks(folder: str | Path = NOTEBOOK_DIR) -> list[Path]:
    """The ``*.ipynb`` files of ``folder``, in name order (``01_...`` to ``05_...``)."""
    path = Path(folder)
    notebooks = sorted(path.glob("*.ipynb"))
    if not notebooks:
        raise NotebookError(f"no notebooks (*.ipynb) in {path}")
    return notebooks


def _kernel_manager() -> Any:
    """A kernel manager whose only kernel is ``sys.executable -m ipykernel_launcher``."""
    from jupyter_client.kernelspec import KernelSpec, KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    class CurrentInterpreter(KernelSpecManager):
        def get_kernel_spec(self, kernel_name: str) -> KernelSpec:
            return KernelSpec(
                argv=[sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                display_name=f"Python ({sys.executable})",
                language="python",
            )

    return AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=CurrentInterpreter())


def _count_images(nb: Any) -> int:
    return sum(
        "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )


def execute_notebook(path: str | Path, out_dir: str | Path = DEFAULT_OUT) -> NotebookRun:
    """Execute one notebook and write the executed copy to ``out_dir/<name>.ipynb``."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    source = Path(path)
    try:
        nb = nbformat.read(source, as_version=4)
    except (OSError, ValueError) as exc:
        raise NotebookError(f"cannot read notebook {source}: {exc}") from None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    output = out / source.name
    client = NotebookClient(
        nb,
        km=_kernel_manager(),
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(source.resolve().parent)}},
    )
    error = None
    start = time.perf_counter()
    try:
        client.execute(cleanup_kc=True)  # shut the kernel down: nbclient keeps a kernel it did not create
    except CellExecutionError as exc:
        error = f"{exc.ename}: {exc.evalue}"
    except (CellTimeoutError, RuntimeError) as exc:  # a cell over CELL_TIMEOUT_S, a dead or mute kernel
        error = f"{type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - start
    nbformat.write(nb, output)
    return NotebookRun(source=source, output=output, seconds=seconds, images=_count_images(nb), error=error)


def execute_all(out_dir: str | Path = DEFAULT_OUT, folder: str | Path = NOTEBOOK_DIR) -> list[NotebookRun]:
    """Execute every notebook of ``folder`` (in name order), logging each outcome."""
    runs = []
    for path in find_notebooks(folder):
        run = execute_notebook(path, out_dir)
        if run.ok:
            log.info("%s: %.1f s, %d figures -> %s", path.name, run.seconds, run.images, run.output)
        else:
            log.error("%s failed after %.1f s: %s (see %s)", path.name, run.seconds, run.error, run.output)
        runs.append(run)
    return runs


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flatmpc.notebooks", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", default=str(DEFAULT_OUT), help=f"executed copies go here (default {DEFAULT_OUT})"
    )
    parser.add_argument("--notebooks", default=str(NOTEBOOK_DIR), help="folder of the notebooks to run")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("flatmpc").setLevel(logging.INFO)  # our progress lines, not nbclient's
    try:
        runs = execute_all(args.out, args.notebooks)
    except NotebookError as exc:
        print(f"flatmpc.notebooks: error: {exc}", file=sys.stderr)
        return 2
    failed = [r for r in runs if not r.ok]
    log.info("%d notebook(s) executed, %d failed", len(runs), len(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
