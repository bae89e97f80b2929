"""Every solver of the nominal tube MPC (eqs. 22-23) behind one protocol.

- :mod:`~flatmpc.solvers.backend`: the :class:`MpcBackend` protocol and :func:`make_backend`;
- :mod:`~flatmpc.solvers.library`: where a generated solver library is found (:func:`resolve_library`);
- :mod:`~flatmpc.solvers.compiled`: a generated C library (ours or CasADi's) through ctypes;
- :mod:`~flatmpc.solvers.clarabel`, :mod:`~flatmpc.solvers.casadi_ipopt`,
  :mod:`~flatmpc.solvers.cvxpy`: the timed peers.
"""

from flatmpc.solvers.backend import BACKENDS, MpcBackend, make_backend
from flatmpc.solvers.library import LIBRARY_ENV, resolve_library, user_build_dir

__all__ = ["BACKENDS", "LIBRARY_ENV", "MpcBackend", "make_backend", "resolve_library", "user_build_dir"]
