"""The ``compiled`` backend of ``backend.py``: the five NLP functions of ``derivatives.py``
compiled to C (the ``sx`` backend evaluates the very same functions with CasADi's virtual
machine instead).

The functions (f, g, ∇f, ∂g/∂x, ∇²L) are compiled once into a shared library cached under
``$STEP_VIABILITY_CACHE`` (default ``~/.cache/step-viability``), keyed by a hash of the
settings, the casadi version, the compiler flags and the source of the transcription, the
derivative assembly and the robot model. Concurrent processes serialise the compilation
with a file lock and install the library atomically.

``$STEP_VIABILITY_CFLAGS`` (default ``DEFAULT_CFLAGS``) replaces the compiler flags: flags
that let the compiler fuse or reorder floating-point operations (``-ffast-math``,
``-march=native`` without ``-ffp-contract=off``) change the rounding, hence IPOPT's path,
and the results stop matching the ``sx`` backend's.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca

from step_viability.psv.derivatives import ipopt_solver, nlp_functions
from step_viability.psv.params import PSVParams
from step_viability.psv.transcription import Transcription
from step_viability.robot.model import build_model

# No contraction of a * b + c into a fused multiply-add (GCC does it by default wherever the
# target has FMA: -march=native on a recent x86-64, any aarch64), so the C code rounds
# exactly as the ``sx`` backend does and both follow the same IPOPT path.
DEFAULT_CFLAGS = "-O2 -ffp-contract=off"


def _cache_dir() -> Path:
    return Path(os.environ.get("STEP_VIABILITY_CACHE", Path.home() / ".cache" / "step-viability"))


def _source_hash(settings: PSVParams, flags: list[str]) -> str:
    here = Path(__file__).resolve()
    # solver-only settings and the settings that are only bounds (lbw, lbg, ubg: numbers
    # passed to IPOPT) do not change the generated code
    solver_only = {
        "step_duration",
        "min_step_length",
        "max_step_length",
        "min_com_height",
        "swing_clearance",
        "trunk_range",
        "max_iter",
        "tol",
        "constraint_tolerance",
        "mu_strategy",
        "initial_guess_fractions",
        "elastic_restart",
        "warm_start_library",
        "warm_start_max_iter",
        "max_resimulation_error",
        "violation_tolerance",
        "refinement_intervals",
        "stored_step",
    }
    text = settings.model_dump_json(exclude=solver_only) + " ".join(flags) + ca.__version__
    for path in (
        here,
        here.with_name("transcription.py"),
        here.with_name("derivatives.py"),
        here.parents[1] / "robot" / "model.py",
        here.parents[1] / "robot" / "impact.py",
        here.parents[1] / "robot" / "parameters.py",
        here.with_name("capture_point.py"),
    ):
        text += path.read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _compiled(fns: dict, settings: PSVParams, flags: list[str]) -> dict:
    """C code of the five NLP functions, compiled once per settings and cached as a .so."""
    so = _cache_dir() / f"psv_nlp_{_source_hash(settings, flags)}.so"
    so.parent.mkdir(parents=True, exist_ok=True)
    with open(so.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not so.exists():
            print("building the compiled PSV problem, once per machine: ~1 min",
                  file=sys.stderr, flush=True)
            _compile(fns, so, flags)
    return {name: ca.external(name, str(so), {"enable_fd": True}) for name in fns}


def _compile(fns: dict, so: Path, flags: list[str]) -> None:
    with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
        gen = ca.CodeGenerator("psv_nlp.c", {"with_header": False})
        for f in fns.values():
            gen.add(f)
        gen.generate(tmp + "/")
        out = Path(tmp) / "psv_nlp.so"
        t0 = time.perf_counter()
        subprocess.run(
            [
                os.environ.get("CC", "gcc"),
                "-fPIC",
                "-shared",
                *flags,
                str(Path(tmp) / "psv_nlp.c"),
                "-o",
                str(out),
                "-lm",
            ],
            check=True,
        )
        os.replace(out, so)  # atomic: a reader never sees a partial library
        if os.environ.get("STEP_VIABILITY_VERBOSE"):
            print(f"compiled {so.name} in {time.perf_counter() - t0:.1f}s", flush=True)


def compiler_available() -> bool:
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def compiled_solver(t: Transcription, ipopt_options: dict) -> ca.Function:
    """IPOPT on the NLP ``t`` with its five NLP functions compiled to C (cached, see the module
    docstring). ``enable_fd`` only lets casadi construct (never evaluate) the gradient
    function it builds for the final multipliers."""
    if t.model.params != build_model().params:
        # the compiled library is cached by settings and source, not by robot parameters
        raise ValueError("the compiled backend supports the Table 1 robot only: use backend='sx'")
    flags = os.environ.get("STEP_VIABILITY_CFLAGS", DEFAULT_CFLAGS).split()
    return ipopt_solver(t, _compiled(nlp_functions(t), t.settings, flags), ipopt_options)
