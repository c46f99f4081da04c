"""Run tests as if on another processor: numpy SIMD limited, OpenBLAS on another kernel.

``python test/other_cpu.py [pytest arguments]`` runs ``python -m pytest ...`` in a
child process with

* ``NPY_DISABLE_CPU_FEATURES``: every numpy dispatch target this CPU enables
  (here X86_V3 = AVX2/FMA3 and X86_V4/AVX512_*), so numpy's loops run their
  baseline (SSE4.2 on x86-64, plain NEON on arm64) kernels;
* ``OPENBLAS_CORETYPE``: another OpenBLAS kernel than the one it picks here
  (Sandybridge, or Prescott when it already is Sandybridge; ARMV8 on arm64);

the same rounding differences a user's machine brings. ``make test`` runs the
``reproducibility`` tests this way once more. The child's ``conftest.py`` checks,
in the pytest process itself, that both overrides took effect (numpy's
``__cpu_features__``; the corename of every loaded OpenBLAS) and stops the run
with exit code 4 if not: an override that silently did nothing would let the
pass prove nothing.
"""

from __future__ import annotations

import ctypes
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

# Set by the runner for the child: what the overrides must have done (JSON).
EXPECT_ENV = "POSEGRAPH_OTHER_CPU_EXPECT"
_CORENAME_SYMBOLS = (
    "scipy_openblas_get_corename64_",
    "scipy_openblas_get_corename",
    "openblas_get_corename64_",
    "openblas_get_corename",
)


def numpy_dispatch_enabled() -> list[str]:
    """numpy's SIMD dispatch targets that are in use in this process."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [name for name in __cpu_dispatch__ if __cpu_features__.get(name)]


def openblas_cores() -> dict[str, str]:
    """``{library file name: OpenBLAS core name}`` of every OpenBLAS loaded (numpy's, scipy's)."""
    import numpy.linalg  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's)

    from posegraph_ros.core.linear import _loaded_openblas_paths

    cores = {}
    for path in _loaded_openblas_paths():
        try:  # RTLD_NOLOAD: a handle to the copy already loaded, never a second one
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD)
        except OSError:
            continue
        for symbol in _CORENAME_SYMBOLS:
            func = getattr(lib, symbol, None)
            if func is not None:
                func.restype = ctypes.c_char_p
                cores[Path(path).name] = func().decode()
                break
    return cores


def other_core(current: str) -> str:
    """An OpenBLAS kernel other than ``current`` that this processor can run."""
    if platform.machine().lower() in {"aarch64", "arm64"}:
        return "ARMV8" if current.upper() != "ARMV8" else "CORTEXA57"
    return "Sandybridge" if current.lower() != "sandybridge" else "Prescott"


def override_env() -> dict[str, str]:
    """The environment of the other-processor pass (on top of ``os.environ``)."""
    disabled = numpy_dispatch_enabled()
    cores = openblas_cores()
    if not cores:
        raise RuntimeError("no OpenBLAS library is loaded: nothing to switch")
    core = other_core(next(iter(cores.values())))
    expect = {"numpy_disabled": disabled, "openblas_core": core}
    return {
        "NPY_DISABLE_CPU_FEATURES": " ".join(disabled),
        "OPENBLAS_CORETYPE": core,
        EXPECT_ENV: json.dumps(expect),
    }


def runtime_summary() -> str:
    """One line: numpy's active SIMD dispatch targets and the OpenBLAS kernels."""
    cores = ", ".join(f"{name.split('-')[0]} {core}" for name, core in openblas_cores().items())
    simd = " ".join(numpy_dispatch_enabled()) or "baseline only"
    return f"numpy SIMD dispatch: {simd}; OpenBLAS: {cores or 'none loaded'}"


def override_problems() -> list[str]:
    """What of the expected overrides (``EXPECT_ENV``) did not take effect in this process."""
    expect = json.loads(os.environ[EXPECT_ENV])
    problems = []
    still_on = set(numpy_dispatch_enabled()) & set(expect["numpy_disabled"])
    if still_on:
        problems.append(f"numpy still dispatches {sorted(still_on)} (NPY_DISABLE_CPU_FEATURES)")
    for name, core in openblas_cores().items():
        if core.lower() != expect["openblas_core"].lower():
            problems.append(f"{name} runs the {core} kernel, not {expect['openblas_core']}")
    return problems


def main(argv: list[str]) -> int:
    """Run pytest with ``argv`` in a child under the overrides; its exit code."""
    env = {**os.environ, **override_env()}
    if not env["NPY_DISABLE_CPU_FEATURES"]:
        print("other-CPU pass: numpy has no dispatch target to disable on this CPU", flush=True)
    print(
        "other-CPU pass: NPY_DISABLE_CPU_FEATURES="
        f"'{env['NPY_DISABLE_CPU_FEATURES']}' OPENBLAS_CORETYPE={env['OPENBLAS_CORETYPE']}",
        flush=True,
    )
    return subprocess.run([sys.executable, "-m", "pytest", *argv], env=env, check=False).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
