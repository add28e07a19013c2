"""The compiled module: stub in step with the module, thread budget, version."""

from __future__ import annotations

import ast
import re
import time
from pathlib import Path

import numpy as np
import pytest

import det6d_rt
from det6d_rt import _ext, ops


def _stub_tree() -> ast.Module:
    return ast.parse(Path(det6d_rt.__file__).with_name("_ext.pyi").read_text())


def _stub_names() -> set:
    names = set()
    for node in _stub_tree().body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


def test_stub_matches_module():
    module_names = {n for n in dir(_ext) if not n.startswith("_")} | {"__version__"}
    assert _stub_names() == module_names


def test_stub_parameters_match_module():
    # pybind11 writes "name(arg: type, arg: type = default) -> ret" as the first docstring line.
    for node in _stub_tree().body:
        if not isinstance(node, ast.FunctionDef):
            continue
        stub_args = [a.arg for a in node.args.args]
        signature = getattr(_ext, node.name).__doc__.splitlines()[0]
        params = signature[signature.index("(") + 1:signature.rindex(") ->")]
        module_args = re.findall(r"(?:^|,\s*)(\w+):", params)
        assert stub_args == module_args, node.name


def test_stub_imports_numpy_once_at_the_top():
    tree = _stub_tree()
    numpy_imports = [n for n in ast.walk(tree) if isinstance(n, ast.Import)
                     and any(a.name == "numpy" for a in n.names)]
    assert len(numpy_imports) == 1 and numpy_imports[0].names[0].asname == "np"
    first_def = next(i for i, n in enumerate(tree.body) if isinstance(n, ast.FunctionDef))
    assert tree.body.index(numpy_imports[0]) < first_def


def test_ops_all_lists_only_public_functions():
    import importlib
    import inspect
    import pkgutil

    assert all(inspect.isfunction(getattr(ops, n)) for n in ops.__all__)
    assert not {"sampling", "neighbors", "geometry", "annotations"} & set(ops.__all__)
    # exactly the thread budget, the pool hold and what every public submodule exports
    want = {"get_num_threads", "set_num_threads", "pool_hold", "pool_holds"}
    for info in pkgutil.iter_modules(ops.__path__):
        if not info.name.startswith("_"):
            want |= set(importlib.import_module(f"det6d_rt.ops.{info.name}").__all__)
    assert sorted(want) == ops.__all__
    namespace: dict = {}
    exec("from det6d_rt.ops import *", namespace)
    assert not any(inspect.ismodule(v) for v in namespace.values())


def test_version_matches_package_metadata():
    from importlib.metadata import PackageNotFoundError, version

    try:
        installed = version("det6d-rt")
    except PackageNotFoundError:
        pytest.skip("det6d-rt is not installed (PYTHONPATH development run)")
    assert det6d_rt.__version__ == installed


def test_thread_budget_roundtrip():
    old = ops.get_num_threads()
    try:
        ops.set_num_threads(2)
        assert ops.get_num_threads() == 2
    finally:
        ops.set_num_threads(old)


@pytest.mark.parametrize("bad", [0, -3])
def test_thread_budget_rejects_non_positive(bad):
    with pytest.raises(ValueError, match=r"n: expected an integer >= 1"):
        ops.set_num_threads(bad)


@pytest.mark.parametrize("big", [2**31, 2**63, 2**64])
def test_thread_budget_rejects_values_beyond_a_c_int(big):
    # a named ValueError, not pybind11's "incompatible function arguments"
    with pytest.raises(ValueError, match=rf"n: expected an integer <= 2147483647, got {big}"):
        ops.set_num_threads(big)


def test_thread_budget_rejects_non_integer():
    with pytest.raises(TypeError, match=r"n: expected an integer"):
        ops.set_num_threads(1.5)


def test_compiled_out_buffer_errors_say_what_was_given():
    values = np.zeros((4, 3), np.float32)
    offsets = np.array([0, 2, 4], np.int64)
    with pytest.raises(ValueError, match=r"out: expected a C-contiguous float32 array, got dtype "
                                         r"float64"):
        _ext.segment_max(values, offsets, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"out: expected a C-contiguous float32 array, got dtype "
                                         r"float32 \(not C-contiguous\)"):
        _ext.segment_max(values, offsets, np.zeros((3, 2), np.float32).T)
    ro = np.zeros((2, 3), np.float32)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match=r"out: expected a writeable array, got a read-only one"):
        _ext.segment_max(values, offsets, ro)
    xyz = np.zeros((1, 5, 3), np.float32)
    with pytest.raises(ValueError, match=r"out indices: expected a list with one array per ball "
                                         r"\(1\), got a list of 2 items"):
        _ext.ball_query_multi(xyz, xyz, [1.0], [0.0], [4], [None, None], None)


@pytest.mark.parametrize("spin_us", ["0", "50", "1000000", "not-a-number"])
def test_thread_pool_poll_setting_keeps_results(spin_us):
    """DET6D_SPIN_US only sets how long the pool's threads poll before they sleep: with none (0),
    a long poll, the default's order and an unparsable value (ignored), calls on 2 threads with
    pauses between them (so that sleeping workers are woken) equal the 1-thread results."""
    import subprocess
    import sys

    from helpers import child_env

    code = """
import hashlib, time
import numpy as np
from det6d_rt import ops
rng = np.random.default_rng(3)
xyz = rng.uniform(-20, 20, (20000, 3)).astype(np.float32)
digest = []
for threads in (1, 2):
    ops.set_num_threads(threads)
    h = hashlib.sha256()
    for i in range(12):
        idx, cnt = ops.ball_query(xyz, xyz[i::7], 1.5, 32)
        h.update(idx.tobytes()); h.update(cnt.tobytes())
        time.sleep(0.002 * (i % 3))
    digest.append(h.hexdigest())
print(digest[0] == digest[1])
"""
    r = subprocess.run([sys.executable, "-c", code], env=child_env(DET6D_SPIN_US=spin_us),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "True"


def test_pool_hold_nests_and_keeps_results():
    """ops.pool_hold counts holds (nested, a release without a hold is ignored), and with the pool
    held — its workers polling through pauses far longer than the ~100 us budget — 2-thread calls
    equal the 1-thread results."""
    assert ops.pool_holds() == 0
    ops.pool_hold(False)  # nothing held: ignored
    assert ops.pool_holds() == 0
    with pytest.raises(TypeError, match="hold: expected a bool, got int"):
        ops.pool_hold(1)
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-20, 20, (20000, 3)).astype(np.float32)
    old = ops.get_num_threads()
    results = []
    try:
        for threads, hold in ((1, False), (2, True)):
            ops.set_num_threads(threads)
            if hold:
                ops.pool_hold(True)
                ops.pool_hold(True)
                assert ops.pool_holds() == 2
            out = []
            for i in range(8):
                out.append(ops.ball_query(xyz, xyz[i::7], 1.5, 32))
                time.sleep(0.003 * (i % 2))
            results.append(out)
            if hold:
                ops.pool_hold(False)
                assert ops.pool_holds() == 1
                ops.pool_hold(False)
    finally:
        while ops.pool_holds():
            ops.pool_hold(False)
        ops.set_num_threads(old)
    assert ops.pool_holds() == 0
    for (i1, c1), (i2, c2) in zip(*results):
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_array_equal(c1, c2)
