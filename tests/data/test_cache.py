"""The on-disk cache: reuse when nothing changed, rebuild when anything did, corrupt entries rebuilt."""

import ast
import importlib
import importlib.util
import inspect
import sys
import types
from pathlib import Path

import pytest
import torch

from hmdlib.data import cache, datasets
from hmdlib.data.datasets import (
    discover_sources,
    prepare_cached,
    prepare_real,
    prepare_sequences,
    prepare_synthetic,
)
from hmdlib.errors import ConfigError, MotionDataError
from tests.data import _cache_builder
from tests.data._toy_motion import toy_dataset


def _same_data(a, b):
    for split in ("train", "validation", "test"):
        x, y = a.split(split), b.split(split)
        assert len(x) == len(y) and x.sequence_names == y.sequence_names
        assert torch.equal(x.global_poses, y.global_poses) and torch.equal(x.canonical, y.canonical)
        assert torch.equal(x.local_rotations, y.local_rotations)
    assert a.manifest_hash == b.manifest_hash


@pytest.fixture
def build_counter():
    calls = []

    def build(lengths=(120, 130, 140, 150, 160)):
        calls.append(1)
        return prepare_sequences(toy_dataset(lengths))

    return build, calls


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("HMD_CACHE_DIR", str(tmp_path / "c"))
    assert cache.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("HMD_CACHE_DIR")
    assert cache.default_cache_dir() == Path.home() / ".cache" / "hmdlib"


def test_reuse_and_rebuild(tmp_path, build_counter):
    build, calls = build_counter
    spec = {"what": "toy", "n": 5}
    first = prepare_cached("toy", spec, build, tmp_path)
    assert not first.from_cache and first.cache_path.is_dir() and len(calls) == 1
    second = prepare_cached("toy", spec, build, tmp_path)
    assert second.from_cache and len(calls) == 1
    _same_data(first, second)
    assert (
        second.manifest["key"] == cache.cache_key(spec)
        and second.manifest["counts"] == first.manifest["counts"]
    )
    other = prepare_cached("toy", {**spec, "n": 6}, build, tmp_path)  # anything changes -> new entry
    assert not other.from_cache and other.cache_path != first.cache_path and len(calls) == 2
    forced = prepare_cached("toy", spec, build, tmp_path, rebuild=True)
    assert not forced.from_cache and "rebuilt on request" in forced.manifest["log"] and len(calls) == 3
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temp files


@pytest.mark.parametrize("damage", ["truncate", "flip", "seal", "foreign", "empty"])
def test_corrupt_entry_is_rebuilt(tmp_path, build_counter, damage, caplog):
    build, calls = build_counter
    spec = {"what": "toy"}
    good = prepare_cached("toy", spec, build, tmp_path)
    data_file = good.cache_path / "data.pt"
    assert sorted(p.name for p in good.cache_path.iterdir()) == ["data.pt"]  # manifest and data: one file
    raw = data_file.read_bytes()
    if damage == "truncate":
        data_file.write_bytes(raw[: len(raw) // 2])
        expected = "truncated"
    elif damage == "flip":  # same size, different bytes: only the content hash can tell
        flipped = bytearray(raw)
        flipped[len(raw) // 2] ^= 0xFF
        data_file.write_bytes(bytes(flipped))
        expected = "does not match"
    elif damage == "seal":  # the digest itself
        data_file.write_bytes(raw[:-1] + (b"0" if raw[-1:] != b"0" else b"1"))
        expected = "does not match"
    elif damage == "foreign":  # another entry's intact file in this entry's place
        other = prepare_cached("toy", {"what": "other"}, build, tmp_path)
        data_file.write_bytes((other.cache_path / "data.pt").read_bytes())
        calls.pop()
        expected = "key mismatch"
    else:
        data_file.write_bytes(b"")
        expected = "truncated"
    with caplog.at_level("WARNING", logger="hmdlib.data.datasets"):
        again = prepare_cached("toy", spec, build, tmp_path)
    assert not again.from_cache and len(calls) == 2
    assert any(expected in line and line.startswith("rebuilt") for line in again.manifest["log"])
    assert expected in caplog.text
    _same_data(good, again)
    reloaded = prepare_cached("toy", spec, build, tmp_path)
    assert reloaded.from_cache and len(calls) == 2  # and the rebuilt entry is reused
    assert reloaded.manifest["data_file"]["bytes"] == data_file.stat().st_size
    assert reloaded.manifest["data_file"] == again.manifest["data_file"]


def test_entry_bytes_are_deterministic(tmp_path):
    """Equal content gives equal bytes: a rebuild writes the same file (the manifest's creation time is the
    file's mtime, not in its bytes). Across processes: test_concurrent_builders_of_one_entry_build_it_once."""

    def build():
        return prepare_sequences(toy_dataset((100, 110, 120, 130)))

    first = prepare_cached("toy", _cache_builder.SPEC, build, tmp_path)
    path = first.cache_path / "data.pt"
    raw = path.read_bytes()
    path.unlink()
    again = prepare_cached("toy", _cache_builder.SPEC, build, tmp_path)
    assert path.read_bytes() == raw and again.manifest["created"] and first.manifest["created"]
    loaded = prepare_cached("toy", _cache_builder.SPEC, build, tmp_path)
    assert loaded.from_cache and loaded.manifest_hash == first.manifest_hash
    assert loaded.manifest["created"] >= first.manifest["created"][:16]


def test_concurrent_builders_of_one_entry_build_it_once(tmp_path):
    """Two processes (spawned interpreters) ask for the same absent entry at once: one builds it (under the
    entry's lock), the other waits and loads it; every load succeeds, all with the same data (issue 11: two builders both built,
    and concurrent loads saw a false "corrupt")."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    n = 2  # three show the same (tried); each spawned interpreter imports torch, about 15 s on 2 busy cores
    results, barrier = ctx.Queue(), ctx.Barrier(n)
    log = tmp_path / "builds.txt"
    workers = [
        ctx.Process(target=_cache_builder.build_or_load, args=(str(tmp_path / "cache"), str(log), barrier, results, r))
        for r in range(n)
    ]  # fmt: skip
    for w in workers:
        w.start()
    outcomes = sorted(results.get(timeout=300) for _ in range(n))
    for w in workers:
        w.join(60)
    assert all(o[1] == "ok" for o in outcomes), outcomes
    assert len(log.read_text().split()) == 1  # built once
    assert sorted(o[2] for o in outcomes) == [False] + [True] * (n - 1)  # one built, the other loaded it
    assert len({o[3] for o in outcomes}) == 1 and len({o[4] for o in outcomes}) == 1
    assert not any("rebuilt" in line for o in outcomes for line in o[5])
    assert [p.name for p in (tmp_path / "cache" / "prepared").iterdir() if p.suffix == ".lock"]
    # and a build in this process writes the spawned builder's file byte for byte (deterministic bytes)
    path = next((tmp_path / "cache").rglob("data.pt"))
    raw = path.read_bytes()
    path.unlink()
    here = prepare_cached(
        "toy",
        _cache_builder.SPEC,
        lambda: prepare_sequences(toy_dataset((100, 110, 120, 130))),
        tmp_path / "cache",
    )
    assert not here.from_cache and path.read_bytes() == raw and here.manifest_hash == outcomes[0][3]


@pytest.mark.slow
def test_loads_never_see_a_half_written_entry_while_it_is_rebuilt(tmp_path):
    """One process rebuilds an entry six times while two others load it in a loop: no load ever finds it
    half written or mismatched (one atomic file). Slow: three spawned interpreters (about a minute here)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    results, barrier = ctx.Queue(), ctx.Barrier(3)
    workers = [
        ctx.Process(target=_cache_builder.read_while_rebuilt, args=(str(tmp_path), barrier, results, r, 6))
        for r in range(3)
    ]
    for w in workers:
        w.start()
    outcomes = sorted(results.get(timeout=300) for _ in range(3))
    for w in workers:
        w.join(60)
    assert outcomes[0][1] == 6
    assert all(o[2] == [] for o in outcomes), outcomes  # no load ever found a corrupt entry
    assert sum(o[1] for o in outcomes[1:]) > 0


def test_no_cache_mode_writes_nothing(tmp_path, build_counter):
    build, _ = build_counter
    data = prepare_cached("toy", {"x": 1}, build, tmp_path, use_cache=False)
    assert data.cache_path is None and not any(tmp_path.iterdir())


@pytest.fixture
def fake_generator(monkeypatch):
    """A stand-in for hmdlib.data.synthetic, so these tests do not depend on the generator's speed."""
    calls = []
    module = types.ModuleType("hmdlib.data.synthetic")

    def generate_dataset(minutes=30.0, seed=0, fps=30.0, sequence_seconds=(20, 60)):
        calls.append((minutes, seed))
        n = max(3, int(minutes * 6))
        return toy_dataset([100 + (seed * 13 + 7 * i) % 50 for i in range(n)], dataset="synthetic", seed=seed)

    module.generate_dataset = generate_dataset
    monkeypatch.setitem(sys.modules, "hmdlib.data.synthetic", module)
    return calls


def test_prepare_synthetic_cached_by_parameters(tmp_path, fake_generator):
    a = prepare_synthetic(minutes=1.0, seed=0, cache_dir=tmp_path)
    b = prepare_synthetic(minutes=1.0, seed=0, cache_dir=tmp_path)
    assert not a.from_cache and b.from_cache and fake_generator == [(1.0, 0)]
    _same_data(a, b)
    assert a.manifest["spec"]["generator"] == {
        "function": "hmdlib.data.synthetic.generate_dataset",
        "minutes": 1.0,
        "seed": 0,
    }
    c = prepare_synthetic(minutes=1.0, seed=1, cache_dir=tmp_path)
    h = prepare_synthetic(minutes=1.0, seed=0, frame="headset", cache_dir=tmp_path)
    assert not c.from_cache and not h.from_cache and h.frame == "headset" and len(fake_generator) == 3
    assert len({a.manifest_hash, c.manifest_hash, h.manifest_hash}) == 3
    with pytest.raises(ConfigError, match="frame"):
        prepare_synthetic(minutes=1.0, frame="world", cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="minutes"):
        prepare_synthetic(minutes=0, cache_dir=tmp_path)


@pytest.mark.skipif(
    importlib.util.find_spec("hmdlib.data.synthetic") is None, reason="synthetic generator not built yet"
)
def test_prepare_synthetic_with_the_real_generator(tmp_path):
    data = prepare_synthetic(minutes=2.0, seed=3, cache_dir=tmp_path)
    assert len(data.train) > 0 and data.train.length == 16 and data.test.length == 64
    assert {"activity", "phase"} <= set(data.train.factor_names)
    assert prepare_synthetic(minutes=2.0, seed=3, cache_dir=tmp_path).from_cache


def test_real_sources_bad_input(tmp_path):
    with pytest.raises(ConfigError, match="empty source list"):
        prepare_real([], cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        prepare_real([tmp_path / "nowhere"], cache_dir=tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ConfigError, match="not a motion file"):
        discover_sources([tmp_path / "notes.txt"])
    with pytest.raises(ConfigError, match="no .bvh or .npz files"):
        discover_sources([tmp_path])
    with pytest.raises(ConfigError, match="workers"):
        (tmp_path / "a.bvh").write_text("x")
        prepare_real([tmp_path], workers=0, cache_dir=tmp_path)


def test_real_cache_follows_file_contents(tmp_path, monkeypatch):
    """Editing a source file changes its hash and rebuilds; unreadable files are skipped and listed."""
    src = tmp_path / "src"
    src.mkdir()
    for i in range(4):
        (src / f"clip{i}.bvh").write_text(f"{100 + 10 * i}")
    (src / "broken.bvh").write_text("oops")
    loads = []

    def fake_load(path, dataset=None, target_fps=30.0):
        loads.append(path)
        text = Path(path).read_text()
        if not text.isdigit():
            raise MotionDataError(f"{path}: not a BVH file")
        (seq,) = toy_dataset([int(text)], dataset=dataset or "fake", seed=len(text))
        seq.name = Path(path).stem
        return seq

    monkeypatch.setattr(datasets, "load_source", fake_load)
    cache_dir = tmp_path / "cache"
    a = prepare_real([src], cache_dir=cache_dir)
    assert not a.from_cache and len(loads) == 5
    assert [s["path"].endswith("broken.bvh") for s in a.manifest["skipped"]] == [True]
    assert a.manifest["counts"]["fake"]["sequences_in"] == 4
    b = prepare_real([src], cache_dir=cache_dir)
    assert b.from_cache and len(loads) == 5
    (src / "clip0.bvh").write_text("200")
    c = prepare_real([src], cache_dir=cache_dir)
    assert not c.from_cache and c.manifest_hash != a.manifest_hash
    tagged = prepare_real([src], dataset="cmu", cache_dir=cache_dir)
    assert not tagged.from_cache and set(tagged.manifest["counts"]) == {"cmu", "total"}
    for f in src.glob("clip*.bvh"):
        f.write_text("oops")
    with pytest.raises(MotionDataError, match="none of the 5 files"):
        prepare_real([src], cache_dir=cache_dir)


def _direct_hmdlib_imports(name: str) -> set[str]:
    """The hmdlib modules that module ``name`` imports (top level or inside functions), packages resolved to the
    module that defines each imported name; constants re-exported by a package count as the package."""
    out = set()
    for node in ast.walk(ast.parse(inspect.getsource(importlib.import_module(name)))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hmdlib"):
            parent = importlib.import_module(node.module)
            for alias in node.names:
                obj = getattr(parent, alias.name)
                is_module = isinstance(obj, types.ModuleType)
                out.add(obj.__name__ if is_module else getattr(obj, "__module__", node.module))
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("hmdlib")}
    # a package's __init__ only re-exports (its names resolve to their modules above)
    return {m for m in out if not hasattr(importlib.import_module(m), "__path__")}


REAL_DATA_MODULES = (  # the modules whose code turns a BVH / AMASS file into prepared windows
    "hmdlib.data.bvh_parser",
    "hmdlib.data.bvh",
    "hmdlib.data.amass",
    "hmdlib.data.retarget",
    "hmdlib.data.sources",
    "hmdlib.data.resample",
    "hmdlib.data.preprocess",
    "hmdlib.data.windows",
    "hmdlib.data.motion",
)


def test_real_cache_key_covers_the_code_the_importers_compute_with(tmp_path, monkeypatch):
    """Every module the importers import is in the real-data key, so editing it rebuilds the imported data.
    Before: hmdlib.geometry.so3 (every BVH Euler angle, AMASS's axis-angle, the retarget's quaternions, the
    resampler's slerp) was not, and a cache built before an edit there was loaded as if nothing had changed."""
    (tmp_path / "clip.bvh").write_text("never read: the spec is captured before the build")
    specs = []
    monkeypatch.setattr(datasets, "prepare_cached", lambda kind, spec, *a, **k: specs.append(spec))
    prepare_real([tmp_path], cache_dir=tmp_path / "cache")
    covered = set(specs[0]["code"])
    assert set(REAL_DATA_MODULES) <= covered
    needed = set().union(*(_direct_hmdlib_imports(m) for m in REAL_DATA_MODULES)) - {"hmdlib.errors"}
    assert "hmdlib.geometry.so3" in needed
    assert needed <= covered, f"not in the real-data cache key: {sorted(needed - covered)}"


@pytest.mark.real_data
def test_real_cmu_and_amass_samples(shared_data, tmp_path):
    pytest.importorskip("hmdlib.data.bvh")
    pytest.importorskip("hmdlib.data.amass")
    data = prepare_real([shared_data / "cmu", shared_data / "amass"], cache_dir=tmp_path)
    counts = data.manifest["counts"]
    assert counts["total"]["sequences_in"] == 5 and not data.manifest["skipped"]
    assert all(r["fps"] == 30.0 and r["downsample"] == 4 for r in data.manifest["sequences"])
    assert counts["total"]["windows"]["train"] == len(data.train) > 0
    assert prepare_real([shared_data / "cmu", shared_data / "amass"], cache_dir=tmp_path).from_cache
