"""The constraint critic compiled to CasADi: ``G(p)`` and its gradient as a ``casadi.Function``.

Built from the network's weights as an expression (MX by default: the faster to evaluate from
Python), or generated as C, compiled with the system compiler and loaded with
``casadi.external`` (cached by a hash of the weights and architecture; a clear warning and the
expression when no compiler is found). A compiled function carries no derivatives of its own:
give solvers that need Hessians (the MPC) the expression.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import casadi as ca

from safectrl.errors import ConfigError, ModelError
from safectrl.io import atomic_path

if TYPE_CHECKING:
    from safectrl.critic.network import ConstraintCritic

FORMAT = "safectrl.critic/1"

# Compiled to CasADi


class CompilerWarning(UserWarning):
    """``to_casadi(..., codegen=True)`` found no C compiler and returned the expression instead."""


_CASADI_ACTIVATIONS: dict[str, Callable[[Any], Any]] = {
    "tanh": ca.tanh,
    "relu": lambda x: ca.fmax(x, 0),
    "softplus": lambda x: ca.fmax(x, 0) + ca.log1p(ca.exp(-ca.fabs(x))),
    "elu": lambda x: ca.fmax(x, 0) + ca.expm1(ca.fmin(x, 0)),  # x > 0: x + expm1(0); else expm1(x)
    "silu": lambda x: x * (0.5 + 0.5 * ca.tanh(0.5 * x)),
}


def casadi_expression(critic: ConstraintCritic, p: Any) -> Any:
    """``G(p)`` as a CasADi expression of a ``(dim, 1)`` SX or MX symbol (the weights in float64)."""
    x = (p - ca.DM(critic.center.double().numpy())) * ca.DM(critic.inv_half.double().numpy())
    layers = critic.linears()
    for i, layer in enumerate(layers):
        W = ca.DM(layer.weight.detach().double().numpy())
        b = ca.DM(layer.bias.detach().double().numpy())
        x = ca.mtimes(W, x) + b
        if i + 1 < len(layers):
            x = _CASADI_ACTIVATIONS[critic.config.activation](x)
    return 0.5 + 0.5 * ca.tanh(0.5 * x)  # the sigmoid, in a form that never overflows


def _expression_function(critic: ConstraintCritic, symbolic: type = ca.SX) -> ca.Function:
    p = symbolic.sym("p", critic.dim)
    g = casadi_expression(critic, p)
    return ca.Function("G", [p], [g, ca.gradient(g, p)], ["p"], ["G", "dG"])


def default_cache_dir() -> Path:
    """Where compiled critics are kept: ``$XDG_CACHE_HOME/safectrl/critic`` (or ``~/.cache/...``)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "safectrl" / "critic"


def find_compiler(compiler: str | None = None) -> str | None:
    """The C compiler to use: ``compiler``, else ``$CC``, else ``gcc`` or ``cc`` on the PATH."""
    names = [compiler] if compiler else [os.environ["CC"]] if os.environ.get("CC") else ["gcc", "cc"]
    return next((found for found in map(shutil.which, names) if found), None)


def critic_hash(critic: ConstraintCritic) -> str:
    """A hash of the architecture and weights (float64 bytes): the compiled library's cache key."""
    h = hashlib.sha256(f"{FORMAT} casadi {ca.__version__} dim {critic.dim} {critic.config.activation} "
                       f"{critic.config.hidden}".encode())
    for name, tensor in sorted(critic.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().double().contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


def to_casadi(critic: ConstraintCritic, *, codegen: bool = False, cache_dir: str | os.PathLike[str] | None = None,
              compiler: str | None = None, symbolic: str = "MX") -> ca.Function:
    """The critic as ``casadi.Function`` ``"G"``: ``p (dim, 1) -> G (1, 1), dG (dim, 1)``.

    By default the weights become an MX expression whose matrix products stay dense MX nodes:
    measured faster to call for one point than the SX expression (``symbolic="SX"``), which
    expands every product into scalar operations. With ``codegen=True`` the SX form (the
    fastest compiled code) is generated as C, compiled with the system compiler
    (:func:`find_compiler`) into a shared library in ``cache_dir`` (default
    :func:`default_cache_dir`) named by :func:`critic_hash`, and loaded with
    ``casadi.external``; a library already compiled for these weights is reused. With no
    compiler found it warns (:class:`CompilerWarning`) and returns the expression.
    """
    if symbolic not in ("SX", "MX"):
        raise ConfigError(f"symbolic={symbolic!r}: use 'SX' or 'MX'")
    fn = _expression_function(critic, ca.SX if symbolic == "SX" else ca.MX)
    if not codegen:
        return fn
    cc = find_compiler(compiler)
    if cc is None:
        wanted = compiler or os.environ.get("CC") or "gcc or cc"
        warnings.warn(f"to_casadi(codegen=True): no C compiler found ({wanted!r} is not an executable on the PATH); "
                      "returning the CasADi expression instead (correct, but slower to call). Install gcc or set $CC.",
                      CompilerWarning, stacklevel=2)
        return fn
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    library = folder / f"critic_{critic_hash(critic)}.so"
    if not library.is_file():
        _compile(_expression_function(critic, ca.SX), library, cc)
    return ca.external("G", str(library))


def _compile(fn: ca.Function, library: Path, cc: str) -> None:
    with tempfile.TemporaryDirectory(prefix="safectrl_critic_") as tmp:
        source = ca.CodeGenerator("G.c", {"with_header": False})
        source.add(fn)
        source.generate(tmp + os.sep)
        with atomic_path(library) as out:
            cmd = [cc, "-O2", "-fPIC", "-shared", os.path.join(tmp, "G.c"), "-o", str(out), "-lm"]
            run = subprocess.run(cmd, capture_output=True, text=True)
            if run.returncode != 0:
                raise ModelError(f"compiling the critic with {' '.join(cmd)} failed (exit {run.returncode}):\n"
                                 f"{run.stderr.strip()[-2000:]}")
