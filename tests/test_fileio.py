"""Info files that cannot run code (the data-only unpickler) and files written whole or not at all."""

from __future__ import annotations

import os
import pickle
import re
import warnings

import numpy as np
import pytest

from dgfusion import cli, fileio
from dgfusion.data import infos as infos_mod
from dgfusion.data import load_infos, read_legacy_infos, read_mmdet3d_infos, read_openpcdet_infos, readers, save_infos
from dgfusion.engine import data as engine_data


class Payload:
    """Unpickling this runs ``exec`` (a stock ``pickle.load`` would write ``marker``)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'a').write('ran')",)


class SystemPayload(Payload):
    def __reduce__(self):
        return os.system, (f"echo ran >> {self.marker}",)


def record(token: str = "t0") -> dict:
    """A valid record of our schema with one box (arrays of the dtypes a real record has)."""
    return {
        "token": token, "scene_name": "scene-1", "timestamp": np.float64(1.5), "lidar_token": "l0",
        "lidar_path": "samples/LIDAR_TOP/a.pcd.bin", "lidar2ego": np.eye(4), "ego2global": np.eye(4),
        "sweeps": [{"path": "sweeps/LIDAR_TOP/b.pcd.bin", "sensor2lidar": np.eye(4), "time_lag": 0.05}],
        "cams": {}, "gt_boxes": np.array([[1, 2, 0, 4, 2, 1.5, 0.3, 0, 0]], np.float32),
        "velocity_valid": np.array([False]), "gt_labels": np.array([0]), "gt_names": ["car"],
        "num_lidar_pts": np.array([7]), "num_radar_pts": np.array([-1]), "valid_flag": np.array([True]),
        "visibility": np.array([4]), "attributes": [""], "instance_tokens": ["i0"], "ann_tokens": ["a0"],
        "hardness": ["unknown"],
    }  # fmt: skip


def ours(payload) -> dict:
    rec = record()
    rec["gt_names"] = [payload]
    return {"metadata": {"format": infos_mod.INFO_FORMAT, "schema": infos_mod.INFO_SCHEMA}, "infos": [rec]}


# One hostile file of each layout: the payload sits where a reader would look.
LAYOUTS = {
    "ours": (ours, load_infos),
    "mmdet3d": (lambda p: {"metainfo": {"classes": ["car"]}, "data_list": [{"token": p, "instances": []}]}, read_mmdet3d_infos),
    "legacy": (lambda p: {"infos": [{"token": "x", "gt_names": [p]}]}, read_legacy_infos),
    "openpcdet": (lambda p: [{"token": p, "lidar_path": "a.bin"}], read_openpcdet_infos),
}


def write_hostile(path, layout: str, marker, payload=Payload):
    path.write_bytes(pickle.dumps(LAYOUTS[layout][0](payload(marker)), protocol=2 if layout == "legacy" else 5))
    return path


def test_a_stock_unpickler_runs_the_payload(tmp_path):
    """The control: the hostile files of these tests do run code under ``pickle.load``."""
    marker = tmp_path / "marker"
    pickle.loads(write_hostile(tmp_path / "h.pkl", "ours", marker).read_bytes())
    assert marker.read_text() == "ran"


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("payload,name", [(Payload, "builtins.exec"), (SystemPayload, f"{os.system.__module__}.system")])
def test_hostile_info_files_are_refused_naming_file_and_global(tmp_path, layout, payload, name):
    marker = tmp_path / "marker"
    path = write_hostile(tmp_path / f"{layout}.pkl", layout, marker, payload)
    reader = LAYOUTS[layout][1]
    for read in {reader, load_infos}:
        with pytest.raises(ValueError, match=rf"info file {re.escape(str(path))} is refused: .*global {re.escape(name)}\b"):
            read(path)
    assert not marker.exists()


def test_planted_caches_and_infos_option_never_run_the_payload(tmp_path, capsys):
    marker = tmp_path / "marker"
    data_root, work = tmp_path / "root", tmp_path / "work"
    data_root.mkdir()
    work.mkdir()
    # WORK_DIR/infos_<split>.pkl: found when the data root has no cache of its own
    cache = write_hostile(work / "infos_train.pkl", "ours", marker)
    with pytest.raises(ValueError, match=rf"{re.escape(str(cache))} is refused: .*builtins\.exec"):
        engine_data.resolve_infos(data_root, None, "train", work)
    # DATA_ROOT/dgfusion_infos_<split>.pkl, looked at first
    planted = write_hostile(data_root / "dgfusion_infos_train.pkl", "legacy", marker, SystemPayload)
    with pytest.raises(ValueError, match=rf"{re.escape(str(planted))} is refused"):
        engine_data.resolve_infos(data_root, None, "train", work)
    # --infos on the command line: one clean error line, exit status 2
    hostile = write_hostile(tmp_path / "given.pkl", "openpcdet", marker)
    rc = cli.main(["train", "bevfusion_small", "--data-root", str(data_root), "--work-dir", str(tmp_path / "w2"),
                   "--infos", str(hostile), "--device", "cpu", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and f"info file {hostile} is refused" in err and "builtins.exec" in err
    assert not marker.exists()


def test_foreign_files_are_unpickled_once(tmp_path, monkeypatch):
    calls = []
    unpickle = readers.common.load_data_pickle
    monkeypatch.setattr(readers.common, "load_data_pickle", lambda f: calls.append(1) or unpickle(f))
    legacy = {"infos": [{"token": "x", "timestamp": 1e6, "lidar_path": "samples/LIDAR_TOP/a.bin",
                         "lidar2ego_translation": [0, 0, 0], "lidar2ego_rotation": [1, 0, 0, 0],
                         "ego2global_translation": [0, 0, 0], "ego2global_rotation": [1, 0, 0, 0]}]}  # fmt: skip
    (tmp_path / "legacy.pkl").write_bytes(pickle.dumps(legacy))
    (tmp_path / "ours.pkl").write_bytes(pickle.dumps({"metadata": {"format": "dgfusion-infos", "schema": 1}, "infos": [record()]}))
    (tmp_path / "openpcdet.pkl").write_bytes(pickle.dumps([]))
    mmdet3d = {"metainfo": {"classes": ["car"]}, "data_list": [{"token": "m", "lidar_points": {"lidar_path": "a.bin"}}]}
    (tmp_path / "mmdet3d.pkl").write_bytes(pickle.dumps(mmdet3d))
    for name, tokens in (("legacy.pkl", ["x"]), ("ours.pkl", ["t0"]), ("openpcdet.pkl", []), ("mmdet3d.pkl", ["m"])):
        calls.clear()
        assert [r["token"] for r in load_infos(tmp_path / name)] == tokens
        assert calls == [1], name


def test_old_caches_and_real_foreign_files_read_through_the_data_only_unpickler(fixtures_dir, tmp_path):
    # A cache as the earlier save_infos wrote it (a stock pickle.dump), at protocols 2 and 5.
    content = {"metadata": {"format": "dgfusion-infos", "schema": 1, "class_names": ("car",)}, "infos": [record("a"), record("b")]}
    (tmp_path / "root").mkdir()
    for protocol in (2, 5):
        (tmp_path / "infos_train.pkl").write_bytes(pickle.dumps(content, protocol=protocol))
        got = engine_data.resolve_infos(tmp_path / "root", None, "train", tmp_path)  # the WORK_DIR cache
        assert [r["token"] for r in got] == ["a", "b"]
        np.testing.assert_array_equal(got[1]["gt_boxes"], record()["gt_boxes"])
        assert got[0]["timestamp"] == 1.5 and isinstance(got[0]["timestamp"], np.float64)
    # The real mmdetection3d v1.x and legacy files: the data-only unpickler gives what pickle.load gives.
    files = sorted(fixtures_dir.glob("nuscenes_*/**/*.pkl"))
    assert len(files) == 3
    for path in files:
        with path.open("rb") as f:
            stock = pickle.load(f)
        with path.open("rb") as f:
            assert _same(fileio.load_data_pickle(f), stock), path
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the parse fixture's convention warnings
            assert load_infos(path)


def _same(a, b) -> bool:
    """Deep equality of unpickled data (arrays by dtype and value, NaN equal to NaN)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    return a == b or (a != a and b != b)


@pytest.mark.parametrize(
    "value",
    [np.arange(6, dtype=np.int16).reshape(2, 3)[:, ::2], np.array(["x", "yy"]), np.array([1, "a", None], dtype=object),
     np.float32(2.5), np.int64(-3), np.bool_(True), {1, 2}, frozenset({"a"}), 1 + 2j, b"\x00\xff", bytearray(b"ab"),
     np.zeros((0, 9), np.float32), np.array([(1, 2.0)], dtype=[("a", "i4"), ("b", "f8")])],
    ids=lambda v: type(v).__name__,
)
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_the_data_only_unpickler_reads_numpy_and_builtin_values(value, protocol):
    data = pickle.dumps({"v": value}, protocol=protocol)
    assert _same(fileio.load_data_pickle(data)["v"], pickle.loads(data)["v"])


@pytest.mark.parametrize(
    "obj,name",
    [(np.ma.masked_array([1.0]), "numpy.ma.core._mareconstruct"), (re.compile("a"), "re._compile"),
     (os.getcwd, "posix.getcwd"), (np.random.default_rng(0), "numpy.random._pickle")],
    ids=["masked", "regex", "function", "generator"],
)
def test_anything_else_is_refused_before_it_is_imported(obj, name):
    with pytest.raises(fileio.ForbiddenGlobalError, match=re.escape(name)):
        fileio.load_data_pickle(pickle.dumps(obj, protocol=4))
    # protocol 2 spells bytes as _codecs.encode(text, "latin1"); any other codec is refused
    crafted = b"\x80\x02c_codecs\nencode\nq\x00X\x03\x00\x00\x00abcq\x01X\x05\x00\x00\x00rot13q\x02\x86q\x03Rq\x04."
    with pytest.raises(fileio.ForbiddenGlobalError, match="rot13"):
        fileio.load_data_pickle(crafted)


def test_save_infos_refuses_records_that_would_not_read_back(tmp_path):
    rec = record()
    rec["extra"] = re.compile("x")  # an extra field is allowed by the schema, but it is no data
    with pytest.raises(ValueError, match=r"infos: not written to .*x\.pkl: .*global re\._compile"):
        save_infos([rec], tmp_path / "x.pkl")
    assert list(tmp_path.iterdir()) == []
    save_infos([record()], tmp_path / "x.pkl")
    assert load_infos(tmp_path / "x.pkl")[0]["token"] == "t0"


# --------------------------------------------------------------------------- whole or not at all


def test_atomic_write_fsyncs_then_renames_and_leaves_the_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "f.bin"
    path.write_bytes(b"old")
    events = []
    fsync, replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(("fsync", os.path.isdir(f"/proc/self/fd/{fd}"))) or fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("replace", os.path.basename(a))) or replace(a, b))
    fileio.atomic_write(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new"
    # the file's data reaches the disk before the rename, and the rename before the call returns
    assert events == [("fsync", False), ("replace", f".f.bin.tmp{os.getpid()}"), ("fsync", True)]

    def half_then_fail(f):
        f.write(b"ne")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def test_save_infos_killed_part_way_keeps_the_previous_file(tmp_path, monkeypatch):
    path = save_infos([record("first")], tmp_path / "infos_train.pkl")

    def fail(fd):
        raise OSError("power cut")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError, match="power cut"):
        save_infos([record("second")], path)
    monkeypatch.undo()
    assert [r["token"] for r in load_infos(path)] == ["first"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["infos_train.pkl"]


def test_remove_temporaries_only_takes_orphans_of_the_named_targets(tmp_path):
    names = [".epoch_2.pth.tmp123", ".latest.pth.tmp9", ".step_7.pth.tmp1", "epoch_1.pth", ".epoch_2.pth.tmpx",
             ".notes.txt.tmp5", "epoch_3.pth.tmp4", ".infos_train.pkl.tmp77"]  # fmt: skip
    for n in names:
        (tmp_path / n).write_text("x")
    from dgfusion.engine.checkpoint import remove_orphans

    assert sorted(p.name for p in remove_orphans(tmp_path)) == [".epoch_2.pth.tmp123", ".latest.pth.tmp9", ".step_7.pth.tmp1"]
    removed = fileio.remove_temporaries(tmp_path, re.compile(re.escape("infos_train.pkl")))
    assert [p.name for p in removed] == [".infos_train.pkl.tmp77"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({".epoch_2.pth.tmpx", ".notes.txt.tmp5", "epoch_1.pth", "epoch_3.pth.tmp4"})


def _save_then_die_part_way(path, seed: int) -> None:
    """Forked child: ``save_infos`` killed (SIGKILL) before its fsync, with a seeded random part of its bytes on disk."""
    import random
    import signal

    def die(fd):
        os.ftruncate(fd, random.Random(seed).randrange(os.fstat(fd).st_size))
        os.kill(os.getpid(), signal.SIGKILL)

    os.fsync = die
    save_infos([record("killed")], path)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_cache_creation_killed_part_way_is_redone_and_its_orphan_removed(tmp_path, monkeypatch, seed):
    import multiprocessing
    import signal

    (tmp_path / "root").mkdir()
    child = multiprocessing.get_context("fork").Process(target=_save_then_die_part_way, args=(tmp_path / "infos_train.pkl", seed))
    child.start()
    child.join(timeout=120)
    assert child.exitcode == -signal.SIGKILL
    # No truncated cache blocks the next run: only the orphaned temporary file is there.
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".infos_train.pkl.tmp{child.pid}", "root"]
    monkeypatch.setattr(infos_mod, "find_version", lambda root: "v1.0-mini")
    monkeypatch.setattr(infos_mod, "create_infos", lambda root, version, split, out_path: save_infos([record()], out_path) and [record()])
    assert engine_data.resolve_infos(tmp_path / "root", None, "train", tmp_path)[0]["token"] == "t0"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["infos_train.pkl", "root"]
    assert load_infos(tmp_path / "infos_train.pkl")[0]["token"] == "t0"


def test_a_hostile_checkpoint_is_refused_unrun(tmp_path):
    """Checkpoints load with ``weights_only=True``: torch's own allow-list refuses the payload."""
    import torch

    from dgfusion.engine import checkpoint as ckpt_io

    marker = tmp_path / "marker"
    path = tmp_path / "hostile.pth"
    torch.save({"model": {"w": torch.ones(1)}, "extra": Payload(marker)}, path)
    with pytest.raises(ValueError, match=r"hostile\.pth could not be read \(UnpicklingError"):
        ckpt_io.load_checkpoint(path)
    assert not marker.exists()
