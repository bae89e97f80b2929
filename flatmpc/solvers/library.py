"""Where the generated solver library of a problem lives: the one resolver every command uses.

Order (:func:`resolve_library`): an explicit ``--library``, then the environment variable
``FLATMPC_LIBRARY``, then ``./codegen/build`` (``./codegen/build-casadi`` for CasADi's solver),
then the per-user build folder :func:`user_build_dir` that ``flatmpc codegen`` fills when
flatmpc runs from a non-editable install. An explicit choice is used as is (a missing or
foreign library is an error at load); the implicit folders are taken only if they hold a
library generated for this very problem (same :func:`~flatmpc.codegen.fingerprint`).

When none does, our solver (not CasADi's, whose build takes minutes) is generated and compiled
once for the design (a few seconds) into :func:`design_build_dir` and reused afterwards: another
``W``, drag, horizon or the nominal baseline's ``Z = {0}`` then needs no ``flatmpc codegen``. The
build goes to a temporary folder renamed into place, so parallel processes never load a
half-written library.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from importlib import resources
from pathlib import Path

from flatmpc.codegen import DIMS_HEADER, SHARED_LIB, build, fingerprint, generate
from flatmpc.errors import SolverUnavailableError
from flatmpc.mpc import CondensedQCQP

LIBRARY_ENV = "FLATMPC_LIBRARY"
SOLVERS = ("flatmpc", "casadi")
SOURCE_ROOT = Path(__file__).resolve().parents[2]
_FINGERPRINT = re.compile(r'#define FLATMPC_FINGERPRINT "([0-9a-f]{64})"')


def local_build_dir(solver: str = "flatmpc") -> Path:
    """``./codegen/build`` (ours) or ``./codegen/build-casadi``, relative to the working directory."""
    return Path("codegen") / ("build" if solver == "flatmpc" else f"build-{solver}")


def user_build_dir(qp: CondensedQCQP, solver: str = "flatmpc") -> Path:
    """``$XDG_CACHE_HOME/flatmpc/<fingerprint>[-casadi]`` (``~/.cache`` without XDG_CACHE_HOME)."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    suffix = "" if solver == "flatmpc" else f"-{solver}"
    return Path(cache) / "flatmpc" / f"{fingerprint(qp)}{suffix}"


def design_build_dir(qp: CondensedQCQP) -> Path:
    """``codegen/build/designs/<key>`` in a checkout, else under the per-user cache; ``key`` hashes
    the problem's fingerprint and the solver core's sources, so a new core never loads an old build."""
    key = hashlib.sha256(fingerprint(qp).encode())
    core = resources.files("flatmpc") / "csrc"
    for source in sorted(core.iterdir(), key=lambda f: f.name):
        key.update(source.read_bytes())
    root = SOURCE_ROOT / local_build_dir() if is_source_checkout() else user_build_dir(qp).parent
    return root / "designs" / key.hexdigest()[:16]


def build_for_design(qp: CondensedQCQP) -> Path:
    """Generate and compile our solver for ``qp`` into :func:`design_build_dir`, unless it is there."""
    folder = design_build_dir(qp)
    if library_fingerprint(folder) == fingerprint(qp):
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=folder.parent))
    try:
        generate(qp, tmp)
        build(tmp)
        tmp.rename(folder)
    except OSError:
        if library_fingerprint(folder) != fingerprint(qp):  # not another process's finished build
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def is_source_checkout() -> bool:
    """flatmpc runs from its source tree (an editable install or the checkout itself)."""
    return (SOURCE_ROOT / "pyproject.toml").is_file() and (SOURCE_ROOT / "flatmpc").is_dir()


def default_out_dir(qp: CondensedQCQP, solver: str = "flatmpc") -> Path:
    """Where ``flatmpc codegen`` builds without ``--out``: the checkout's ``codegen/build[-casadi]``
    from a source tree, else :func:`user_build_dir` (found again by :func:`resolve_library`)."""
    if is_source_checkout():
        return SOURCE_ROOT / local_build_dir(solver)
    return user_build_dir(qp, solver)


def library_fingerprint(folder: Path) -> str | None:
    """The fingerprint a build folder was generated for (from its ``flatmpc_dims.h``), or None."""
    try:
        match = _FINGERPRINT.search((folder / DIMS_HEADER).read_text())
    except OSError:
        return None
    return match.group(1) if match and (folder / SHARED_LIB).is_file() else None


def resolve_library(qp: CondensedQCQP, library: str | Path | None = None, solver: str = "flatmpc") -> Path:
    """The build folder (or ``.so``) of the generated ``solver`` ("flatmpc" or "casadi") for ``qp``.

    Raises :class:`~flatmpc.errors.SolverUnavailableError` naming the places searched.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown generated solver {solver!r}: expected one of {', '.join(SOLVERS)}")
    if library is not None:
        return Path(library)
    if os.environ.get(LIBRARY_ENV):
        return Path(os.environ[LIBRARY_ENV])
    wanted = fingerprint(qp)
    candidates = [local_build_dir(solver), user_build_dir(qp, solver)]
    if is_source_checkout():
        candidates.insert(1, SOURCE_ROOT / local_build_dir(solver))
    for folder in candidates:
        if library_fingerprint(folder) == wanted:
            return folder
    if solver == "flatmpc":
        return build_for_design(qp)
    searched = ", ".join(str(c) for c in candidates)
    flag = "" if solver == "flatmpc" else " --solver casadi"
    raise SolverUnavailableError(
        f"no compiled {solver} solver for this design in {searched}; run `flatmpc codegen{flag}` "
        f"(or pass --library DIR, or set {LIBRARY_ENV})"
    )
