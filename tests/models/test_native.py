"""The build cache key and the first-use build of the native loops (``native.py``)."""

import sys
import time

import pytest
from torch.utils import cpp_extension

from lssm_cli.models import native


def _key_in_venv(monkeypatch, root, python="3.12.3 (main)"):
    monkeypatch.setattr(cpp_extension, "include_paths", lambda *a, **k: [f"{root}/site-packages/torch/include"])
    monkeypatch.setattr(cpp_extension, "library_paths", lambda *a, **k: [f"{root}/site-packages/torch/lib"])
    monkeypatch.setattr(sys, "version", python)
    return native.build_key()


def test_the_cache_key_is_the_same_in_every_virtual_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", sys.executable)  # any runnable program: its --version output is its identity
    a = _key_in_venv(monkeypatch, "/home/a/.venv/lib/python3.12")
    assert _key_in_venv(monkeypatch, "/srv/b/env/lib/python3.12", python="3.12.4 (other)") == a
    assert native._compile_command(native.SOURCE, tmp_path / "x.so")[0] == sys.executable
    # ...and changes with what changes the binary: the source, the compiler, the flags
    src = tmp_path / "slds_fused.cpp"
    src.write_text(native.SOURCE.read_text() + "\n// changed\n")
    monkeypatch.setattr(native, "SOURCE", src)
    assert _key_in_venv(monkeypatch, "/home/a/.venv/lib/python3.12") != a
    monkeypatch.undo()
    monkeypatch.setenv("CXX", sys.executable)
    monkeypatch.setattr(native, "compiler_version", lambda cxx: "g++ (GCC) 99.1")
    assert _key_in_venv(monkeypatch, "/home/a/.venv/lib/python3.12") != a


def test_a_build_is_announced_and_fit_times_exclude_it(monkeypatch, tmp_path, write_dataset):
    from lssm_cli.models.train import FitConfig, fit

    heard = []

    def slow_failing_compile(out):
        time.sleep(1.0)
        raise RuntimeError("no compiler in this test")

    monkeypatch.setattr(native, "_loaded", {})  # as in a fresh process
    monkeypatch.setattr(native, "_build_callbacks", [heard.append])
    monkeypatch.setattr(native, "_library_path", lambda: tmp_path / "not-built-yet.so")
    monkeypatch.setattr(native, "_compile", slow_failing_compile)
    data = write_dataset(tmp_path / "d.h5", episodes=3)
    with pytest.warns(UserWarning, match="native SLDS-DVBF loops unavailable"):
        result = fit([data], tmp_path / "m.ckpt", FitConfig(), steps=4)
    assert heard == [native.BUILD_MESSAGE]
    assert result.seconds < 1.0  # four small steps, not the 1 s build before them
