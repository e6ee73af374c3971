"""The on-disk cache of host-side design results (jaxdrive.cache.cached_arrays): gain tables, path tables, policy Q."""

import numpy as np
import pytest

from jaxdrive import cache, mdp
from jaxdrive.sim import design, policy


def _counting(arrays):
    calls = []

    def compute():
        calls.append(1)
        return {k: np.array(v) for k, v in arrays.items()}

    return compute, calls


ARRAYS = {"G": np.arange(12, dtype=np.float32).reshape(3, 4) / 7, "H": np.array([1e-30, -0.0, np.pi], np.float64)}


def _entries(folder):
    d = folder / "design"
    return sorted(d.glob("*.npz")) if d.is_dir() else []


def _same_bits(a, b):
    assert set(a) == set(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
        assert a[k].tobytes() == b[k].tobytes(), k


def test_a_second_call_loads_the_same_bits_without_computing(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", str(tmp_path))
    compute, calls = _counting(ARRAYS)
    first = cache.cached_arrays("t", (1, "a"), compute)
    second = cache.cached_arrays("t", (1, "a"), compute)
    assert len(calls) == 1 and len(_entries(tmp_path)) == 1
    _same_bits(first, ARRAYS)
    _same_bits(second, ARRAYS)
    cache.cached_arrays("t", (2, "a"), compute)  # other inputs: another entry, computed
    assert len(calls) == 2 and len(_entries(tmp_path)) == 2


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "other_key"])
def test_a_damaged_entry_is_recomputed_and_rewritten(tmp_path, monkeypatch, damage):
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", str(tmp_path))
    compute, calls = _counting(ARRAYS)
    cache.cached_arrays("t", ("x",), compute)
    (entry,) = _entries(tmp_path)
    data = entry.read_bytes()
    if damage == "truncate":
        entry.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        entry.write_bytes(data[:40] + bytes(b ^ 0xFF for b in data[40:200]) + data[200:])
    elif damage == "empty":
        entry.write_bytes(b"")
    else:  # a valid npz holding another key's arrays (a hash collision): not used
        np.savez(entry, G=np.zeros(1), __key__=np.asarray("something else"))
    out = cache.cached_arrays("t", ("x",), compute)
    assert len(calls) == 2
    _same_bits(out, ARRAYS)
    _same_bits(cache.cached_arrays("t", ("x",), compute), ARRAYS)  # the rewritten entry loads
    assert len(calls) == 2


@pytest.mark.parametrize("off", ["off", "", "0"])
def test_the_cache_off_computes_every_time_and_writes_nothing(tmp_path, monkeypatch, off):
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", off)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    compute, calls = _counting(ARRAYS)
    for _ in range(2):
        _same_bits(cache.cached_arrays("t", (), compute), ARRAYS)
    assert len(calls) == 2
    assert list(tmp_path.rglob("*")) == []


def test_an_unwritable_folder_only_skips_the_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", str(blocker))
    compute, calls = _counting(ARRAYS)
    _same_bits(cache.cached_arrays("t", (), compute), ARRAYS)
    assert len(calls) == 1


def test_the_key_covers_the_design_code():
    mods = {m.__name__ for m in cache._project_modules(design._design_gain_tables.__module__)}
    assert {"jaxdrive.tracking", "jaxdrive.kernels.control", "jaxdrive.kernels.vehicle", "jaxdrive.params",
            "jaxdrive.kernels.bezier"} <= mods
    assert {"jaxdrive.mdp", "jaxdrive.kernels.qlearning"} <= {m.__name__ for m in cache._project_modules(
        policy.__name__)}


def test_cached_path_tables_equal_a_fresh_design(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", str(tmp_path))
    fresh = design._design_path_tables(4.0)
    for _ in range(2):  # written, then loaded
        tab, lens = design._path_tables.__wrapped__(4.0)
        _same_bits({"tab": tab, "lens": lens}, {"tab": np.asarray(fresh[0]), "lens": np.asarray(fresh[1])})
    assert [p.name.split("-")[0] for p in _entries(tmp_path)] == ["paths"]


def test_the_cached_policy_q_equals_a_fresh_mdp_solve(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", str(tmp_path))
    full, quick = mdp.solve("overtaking", n_lanes=3), mdp.solve("overtaking", n_lanes=3, check=False)
    assert quick.failures is None and full.failures is not None and np.array_equal(quick.q, full.q)
    ref = np.asarray(full.q, np.float32)
    for _ in range(2):  # solved and written, then loaded
        _same_bits({"q": policy._overtaking_q_np.__wrapped__(3)}, {"q": ref})
    assert [p.name.split("-")[0] for p in _entries(tmp_path)] == ["overtaking_q"]
