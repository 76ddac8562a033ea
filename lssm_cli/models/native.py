"""Build and load the C++ loops of the fused SLDS-DVBF recursion (``slds_fused.cpp``).

Built on first use with the system C++ compiler against the installed torch (about 12 s on
2 cores, once per source, compiler, flags and torch version, whichever virtual environment
asks), cached as ``~/.cache/lssm/native/<hash>.so`` (``LSSM_CACHE_DIR`` moves it); written
to a temporary file and renamed, so a killed build leaves nothing half-written and
concurrent builds are harmless. Callbacks registered with ``on_build`` hear of a build
before it starts (the CLI says so on stderr). Where no compiler is found or the build
fails, the fused recursion falls back to its Python loops (same values, slower) with one
warning. ``LSSM_NATIVE=0`` turns the native loops off.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

SOURCE = Path(__file__).with_name("slds_fused.cpp")
BUILD_MESSAGE = "compiling the native SLDS-DVBF loops (once, about 12 s)"
_loaded: dict[str, object] = {}
_build_callbacks: list[Callable[[str], None]] = []


def on_build(callback: Callable[[str], None]) -> None:
    """Call ``callback(BUILD_MESSAGE)`` before each compilation."""
    if callback not in _build_callbacks:
        _build_callbacks.append(callback)


def cache_dir() -> Path:
    root = os.environ.get("LSSM_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "lssm")
    return Path(root) / "native"


def compiler() -> str:
    """The C++ compiler: ``CXX``, else ``c++`` or ``g++`` on PATH (RuntimeError if none)."""
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        raise RuntimeError("no C++ compiler found (c++ or g++; set CXX)")
    return cxx


def _compile_command(src: Path, out: Path) -> list[str]:
    import torch
    from torch.utils import cpp_extension

    cxx = compiler()
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    lib = cpp_extension.library_paths()[0]
    return [cxx, "-O3", "-std=c++20", "-fPIC", "-shared", "-fopenmp", f"-D_GLIBCXX_USE_CXX11_ABI={abi}",
            *(f"-I{p}" for p in cpp_extension.include_paths()),
            str(src), "-o", str(out), f"-L{lib}", f"-Wl,-rpath,{lib}", "-lc10", "-ltorch_cpu", "-ltorch"]


@lru_cache(maxsize=None)
def compiler_version(cxx: str) -> str:
    """The compiler's ``--version`` output (its identity in a build key)."""
    try:
        return subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def library_key(*parts: bytes) -> str:
    """The cache key of a compiled library: a short hash of what it depends on."""
    return hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]


def build_key() -> str:
    """What the binary depends on: the source, the compiler (its ``--version``), the flags
    without the paths of torch's headers and libraries (they differ per virtual
    environment, not per binary), and the torch version (with its C++ ABI flag among the
    flags). Python is not among them: the library links torch's C++ libraries only, which
    torch has loaded (by name) before this library is, whichever environment built it."""
    import torch

    cmd = _compile_command(SOURCE, Path("out.so"))
    flags = [a for a in cmd[1:] if not a.startswith(("-I", "-L", "-Wl,-rpath")) and a not in (str(SOURCE), "out.so")]
    return library_key(SOURCE.read_bytes(), compiler_version(cmd[0]).encode(), " ".join(flags).encode(), torch.__version__.encode())


def _library_path() -> Path:
    return cache_dir() / f"lssm_fused_{build_key()}.so"


def build() -> Path:
    """Compile ``slds_fused.cpp`` unless this build of it is cached."""
    return build_cached(_library_path(), _compile, BUILD_MESSAGE)


def build_cached(path: Path, compile_to: Callable[[Path], None], message: str) -> Path:
    """``path`` if it exists, else ``compile_to(tmp)`` announced with ``message`` to the
    ``on_build`` callbacks, and ``tmp`` renamed to ``path`` (nothing left on failure)."""
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    for callback in _build_callbacks:
        callback(message)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        compile_to(Path(tmp))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def run_compiler(command: list[str], name: str) -> None:
    """Run a compile ``command`` (RuntimeError naming ``name`` and the first error line)."""
    try:
        res = subprocess.run(command, capture_output=True, text=True)
    except OSError as e:  # the compiler named by CXX cannot be run
        raise RuntimeError(f"cannot run the C++ compiler: {e}") from e
    if res.returncode != 0:
        first = next((ln for ln in res.stderr.splitlines() if "error" in ln), res.stderr.strip()[:200])
        raise RuntimeError(f"compiling {name} failed: {first}")


def _compile(out: Path) -> None:
    run_compiler(_compile_command(SOURCE, out), SOURCE.name)


def fused_ops():
    """``torch.ops.lssm_fused`` (``forward_loop``, ``backward_loop``), or None where the
    native loops are turned off (``LSSM_NATIVE=0``) or could not be built (warned once)."""
    if "ops" in _loaded:
        return _loaded["ops"]
    import torch

    ops = None
    if os.environ.get("LSSM_NATIVE", "1") != "0":
        try:
            torch.ops.load_library(str(build()))
            ops = torch.ops.lssm_fused
        except (RuntimeError, OSError) as e:
            warnings.warn(f"lssm: native SLDS-DVBF loops unavailable ({e}); the SLDS-DVBF uses its Python "
                          "loops (same results, slower). LSSM_NATIVE=0 silences this.", stacklevel=2)
    _loaded["ops"] = ops
    return ops
