"""Tests of lifd.data.hdf5: robomimic / LIBERO HDF5 demo files to and from the episode store.

Small robomimic-like files are built with h5py here (LIBERO-style attributes, uint8 images,
float64 states, demos 0..11 so that name order and numeric order differ), imported and compared
array by array and attribute by attribute; exported files are reopened with h5py; round trips
must give bit-identical arrays and equal metadata; bad files must raise lifd errors that name the
demo and the key, and leave nothing behind.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from lifd.data import EpisodeStore, Field
from lifd.data import hdf5 as h5
from lifd.data.hdf5 import FILE_ATTR_LIMIT, export_hdf5, import_hdf5
from lifd.errors import (
    InvalidInputError,
    LifdError,
    NonFiniteError,
    StoreIOError,
    StoreStateError,
    UnknownFieldError,
)

N_DEMOS = 12
ENV_ARGS = {"env_name": "LIBERO_Kitchen", "env_type": 1, "env_kwargs": {"camera_heights": 8}}
PROBLEM_INFO = {"problem_name": "libero_kitchen", "language_instruction": "open the drawer"}


# --- helpers -------------------------------------------------------------------------------


def demo_length(i: int) -> int:
    return 3 + (i * 5) % 7


def demo_arrays(i: int, action_dtype: str = "f4") -> dict[str, np.ndarray]:
    """The datasets of demo ``i`` (path inside the demo group -> array)."""
    rng = np.random.default_rng(100 + i)
    t = demo_length(i)
    dones = np.zeros(t, dtype=np.uint8)
    dones[-1] = 1
    return {
        "obs/agentview_rgb": rng.integers(0, 256, size=(t, 8, 8, 3), dtype=np.uint8),
        "obs/eye_in_hand_rgb": rng.integers(0, 256, size=(t, 8, 8, 3), dtype=np.uint8),
        "obs/joint_states": rng.standard_normal((t, 7)),
        "obs/ee-pos": rng.standard_normal((t, 3)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(t, 7)).astype(action_dtype),
        "rewards": (np.arange(t) == t - 1).astype(np.float64),
        "dones": dones,
        "states": rng.standard_normal((t, 10)),
        "robot_states": rng.standard_normal((t, 9)),  # LIBERO extra: not imported
        "next_obs/agentview_rgb": rng.integers(0, 256, size=(t, 8, 8, 3), dtype=np.uint8),
    }


def demo_attrs(i: int) -> dict[str, Any]:
    """LIBERO-style attributes of demo ``i`` as written."""
    return {
        "num_samples": np.int64(demo_length(i)),
        "init_state": np.arange(10) * 0.125 + i,
        "model_file": f"<mujoco model='kitchen_{i}'/>",
        "operator": np.bytes_(b"human"),
        "success": np.bool_(i % 2 == 0),
        "seed": np.int32(7 * i),
    }


def demo_attrs_json(i: int) -> dict[str, Any]:
    """The same attributes as the store's JSON metadata should hold them."""
    return {
        "num_samples": demo_length(i),
        "init_state": (np.arange(10) * 0.125 + i).tolist(),
        "model_file": f"<mujoco model='kitchen_{i}'/>",
        "operator": "human",
        "success": i % 2 == 0,
        "seed": 7 * i,
    }


FILE_ATTRS = {
    "problem_info": json.dumps(PROBLEM_INFO),
    "bddl_file_content": "(define (problem kitchen))",
    "num_demos": N_DEMOS,
    "macros_image_convention": "opengl",
}


def make_file(
    path: Path,
    *,
    n: int = N_DEMOS,
    action_dtype: str = "f4",
    mask: bool = True,
    edit: Callable[[h5py.File], None] | None = None,
) -> Path:
    """A robomimic/LIBERO-like demo file; ``edit`` may break it afterwards."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for i in reversed(range(n)):  # creation order is not the order to read
            grp = data.create_group(f"demo_{i}")
            for key, value in demo_arrays(i, action_dtype).items():
                grp.create_dataset(key, data=value)
            for key, value in demo_attrs(i).items():
                grp.attrs[key] = value
            total += demo_length(i)
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(ENV_ARGS)
        for key, value in FILE_ATTRS.items():
            data.attrs[key] = value
        if mask:
            f.create_dataset("mask/train", data=np.array([f"demo_{i}" for i in range(n - 2)], "S"))
            f.create_dataset("mask/valid", data=np.array([f"demo_{n - 2}", f"demo_{n - 1}"], "S"))
        if edit is not None:
            edit(f)
    return path


def expected_meta(i: int, source: str, n: int = N_DEMOS, mask: bool = True) -> dict[str, Any]:
    meta: dict[str, Any] = {"env_args": ENV_ARGS, "file_attrs": FILE_ATTRS, **demo_attrs_json(i)}
    if mask:
        meta["filter_keys"] = ["train"] if i < n - 2 else ["valid"]
    meta["source"] = source
    meta["demo"] = f"demo_{i}"
    return meta


def same_bytes(got: np.ndarray, want: np.ndarray) -> bool:
    got, want = np.asarray(got), np.asarray(want)
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def listing(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir())


@pytest.fixture
def libero(tmp_path: Path) -> Path:
    return make_file(tmp_path / "kitchen_demo.hdf5")


# --- import --------------------------------------------------------------------------------


def test_import_fields_arrays_and_meta(libero: Path, tmp_path: Path) -> None:
    store = import_hdf5(libero, tmp_path / "store", progress=False)
    assert store.fields == (
        Field("obs_agentview_rgb", "u8", (8, 8, 3)),
        Field("obs_ee_pos", "f32", (3,)),
        Field("obs_eye_in_hand_rgb", "u8", (8, 8, 3)),
        Field("obs_joint_states", "f64", (7,)),
        Field("action", "f32", (7,)),
        Field("reward", "f64", ()),
        Field("done", "u8", ()),
    )
    assert len(store) == N_DEMOS
    assert store.lengths.tolist() == [demo_length(i) for i in range(N_DEMOS)]
    for i in range(N_DEMOS):
        want = demo_arrays(i)
        ep = store.episode(i)
        assert same_bytes(ep["obs_agentview_rgb"], want["obs/agentview_rgb"])
        assert same_bytes(ep["obs_eye_in_hand_rgb"], want["obs/eye_in_hand_rgb"])
        assert same_bytes(ep["obs_joint_states"], want["obs/joint_states"])
        assert same_bytes(ep["obs_ee_pos"], want["obs/ee-pos"])
        assert same_bytes(ep["action"], want["actions"])
        assert same_bytes(ep["reward"], want["rewards"])
        assert same_bytes(ep["done"], want["dones"])
        assert store.meta(i) == expected_meta(i, "kitchen_demo.hdf5")
    # The store was closed for writing and reopens with the same content.
    again = EpisodeStore.open(tmp_path / "store")
    assert again.fields == store.fields
    assert again.meta(11) == store.meta(11)


def test_import_orders_demos_numerically(libero: Path, tmp_path: Path) -> None:
    with h5py.File(libero) as f:
        assert list(f["data"])[:4] == ["demo_0", "demo_1", "demo_10", "demo_11"]  # name order
    store = import_hdf5(libero, tmp_path / "store", progress=False)
    assert [store.meta(i)["demo"] for i in range(len(store))] == [
        f"demo_{i}" for i in range(N_DEMOS)
    ]
    assert store.filter(demo="demo_10") == [10]
    assert store.filter(filter_keys=["valid"]) == [10, 11]


def test_import_skips_other_data_members(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        f["data"].create_group("not_a_demo")
        f["data"].create_dataset("demo_x", data=np.zeros(3))

    path = make_file(tmp_path / "f.hdf5", n=3, edit=edit)
    store = import_hdf5(path, tmp_path / "store", progress=False)
    assert [store.meta(i)["demo"] for i in range(3)] == ["demo_0", "demo_1", "demo_2"]


def test_import_obs_keys_and_states(tmp_path: Path) -> None:
    store = import_hdf5(
        make_file(tmp_path / "f.hdf5", n=4),
        tmp_path / "store",
        obs_keys=["joint_states", "agentview_rgb"],
        include_states=True,
        progress=False,
    )
    assert [f.name for f in store.fields] == [
        "obs_joint_states",
        "obs_agentview_rgb",
        "action",
        "reward",
        "done",
        "state",
    ]
    assert store.fields[-1] == Field("state", "f64", (10,))
    for i in range(4):
        want = demo_arrays(i)
        assert same_bytes(store.episode(i)["state"], want["states"])
        assert same_bytes(store.episode(i)["obs_joint_states"], want["obs/joint_states"])


def test_import_without_mask_rewards_or_dones(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        for i in range(3):
            del f[f"data/demo_{i}/rewards"]
            del f[f"data/demo_{i}/dones"]

    path = make_file(tmp_path / "f.hdf5", n=3, mask=False, edit=edit)
    store = import_hdf5(path, tmp_path / "store", progress=False)
    assert "reward" not in {f.name for f in store.fields}
    assert "done" not in {f.name for f in store.fields}
    assert store.meta(2) == expected_meta(2, "f.hdf5", n=3, mask=False)
    assert "filter_keys" not in store.meta(0)


def test_import_float64_actions_and_bool_dones(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        for i in range(2):
            dones = f[f"data/demo_{i}/dones"][()].astype(bool)
            del f[f"data/demo_{i}/dones"]
            f[f"data/demo_{i}/dones"] = dones

    path = make_file(tmp_path / "f.hdf5", n=2, action_dtype="f8", edit=edit)
    store = import_hdf5(path, tmp_path / "store", progress=False)
    fields = {f.name: f for f in store.fields}
    assert fields["action"] == Field("action", "f64", (7,))
    assert fields["done"] == Field("done", "bool", ())
    assert same_bytes(store.episode(1)["action"], demo_arrays(1, "f8")["actions"])
    assert store.episode(1)["done"].tolist() == [False] * (demo_length(1) - 1) + [True]


@pytest.mark.parametrize(
    ("dtype", "store_dtype"),
    [
        ("u1", "u8"),
        ("i1", "i32"),
        ("<i2", "i32"),
        ("<u2", "i32"),
        ("<i4", "i32"),
        ("<u4", "i64"),
        ("<i8", "i64"),
        ("<f2", "f16"),
        (">f4", "f32"),
        (">f8", "f64"),
        ("?", "bool"),
    ],
)
def test_import_dtypes_kept_or_widened(tmp_path: Path, dtype: str, store_dtype: str) -> None:
    info = np.iinfo(dtype) if np.dtype(dtype).kind in "iu" else None
    rng = np.random.default_rng(0)
    values = {}

    def edit(f: h5py.File) -> None:
        for i in range(2):
            t = demo_length(i)
            if info is not None:
                v = rng.integers(
                    info.min,
                    info.max,
                    size=(t, 4),
                    dtype=np.dtype(dtype).newbyteorder("="),
                    endpoint=True,
                )
                v = v.astype(dtype)
            elif dtype == "?":
                v = rng.random((t, 4)) < 0.5
            else:
                v = rng.standard_normal((t, 4)).astype(dtype)
            f[f"data/demo_{i}/obs/depth"] = v
            values[i] = v

    path = make_file(tmp_path / "f.hdf5", n=2, edit=edit)
    store = import_hdf5(path, tmp_path / "store", obs_keys=["depth"], progress=False)
    field = store.fields[0]
    assert field == Field("obs_depth", store_dtype, (4,))  # type: ignore[arg-type]
    for i in range(2):
        got = store.episode(i)["obs_depth"]
        assert got.dtype == field.numpy_dtype
        assert np.array_equal(got, values[i])  # values kept exactly


def test_import_progress_bar_on_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = make_file(tmp_path / "kitchen_demo.hdf5", n=3)
    import_hdf5(path, tmp_path / "a", progress=False)
    quiet = capsys.readouterr()
    assert quiet.out == ""
    assert quiet.err == ""
    import_hdf5(path, tmp_path / "b", progress=True)
    shown = capsys.readouterr()
    assert shown.out == ""
    assert "kitchen_demo.hdf5" in shown.err
    assert "3/3" in shown.err


def test_import_skips_large_file_attrs_with_a_warning(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        f["data"].attrs["bddl_file_content"] = "x" * FILE_ATTR_LIMIT

    path = make_file(tmp_path / "f.hdf5", n=2, edit=edit)
    with pytest.warns(UserWarning, match="bddl_file_content") as caught:
        store = import_hdf5(path, tmp_path / "store", progress=False)
    assert caught[0].filename == __file__  # the warning points at the caller
    assert "bddl_file_content" not in store.meta(0)["file_attrs"]
    assert store.meta(0)["file_attrs"]["problem_info"] == json.dumps(PROBLEM_INFO)
    assert store.meta(0)["env_args"] == ENV_ARGS


def test_import_json_safe_attrs(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        g = f["data/demo_0"]
        g.attrs["nan"] = np.float32(np.nan)
        g.attrs["empty"] = h5py.Empty("f8")
        g.attrs["names"] = np.array([b"a", b"bc"])
        g.attrs["grid"] = np.arange(6, dtype=np.uint16).reshape(2, 3)
        g.attrs["flags"] = np.array([True, False])
        g.attrs["text"] = "plain"
        f["data"].attrs["env_args"] = "not json {"

    path = make_file(tmp_path / "f.hdf5", n=1, edit=edit)
    meta = import_hdf5(path, tmp_path / "store", progress=False).meta(0)
    assert meta["nan"] is None
    assert meta["empty"] is None
    assert meta["names"] == ["a", "bc"]
    assert meta["grid"] == [[0, 1, 2], [3, 4, 5]]
    assert meta["flags"] == [True, False]
    assert meta["text"] == "plain"
    assert meta["env_args"] == "not json {"


def test_import_nan_refused_then_allowed(tmp_path: Path) -> None:
    bits = np.array([0x7FC00001, 0xFFC12345, 0x3F800000], dtype="<u4").view("<f4")

    def edit(f: h5py.File) -> None:
        ee = f["data/demo_1/obs/ee-pos"][()]
        ee[0] = bits
        f["data/demo_1/obs/ee-pos"][...] = ee

    path = make_file(tmp_path / "f.hdf5", n=3, edit=edit)
    # NaN in a field that forbids it is a NonFiniteError (an InvalidInputError).
    with pytest.raises(NonFiniteError, match="demo_1") as err:
        import_hdf5(path, tmp_path / "store", progress=False)
    assert "obs_ee_pos" in str(err.value)
    assert not (tmp_path / "store").exists()  # the partial store (demo_0) was removed

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InvalidInputError):
        import_hdf5(path, empty, progress=False)
    assert listing(empty) == []  # an existing empty directory is left empty

    store = import_hdf5(path, tmp_path / "nan", allow_nan=True, progress=False)
    assert {f.name: f.allow_nan for f in store.fields}["obs_ee_pos"]
    assert not {f.name: f.allow_nan for f in store.fields}["obs_agentview_rgb"]
    assert store.episode(1)["obs_ee_pos"][0].tobytes() == bits.tobytes()


def test_import_float_attrs_exactly(tmp_path: Path) -> None:
    state = np.linspace(0, 1, 10) + 1  # 1.6666666666666665 comes back as ...663

    def edit(f: h5py.File) -> None:
        f["data/demo_0"].attrs["init_state"] = state

    path = make_file(tmp_path / "f.hdf5", n=1, edit=edit)
    meta = import_hdf5(path, tmp_path / "store", progress=False).meta(0)
    assert meta["init_state"] == state.tolist()


# --- import errors -------------------------------------------------------------------------


def assert_refused(
    path: Path, dst: Path, error: type[LifdError], *words: str, **kwargs: Any
) -> None:
    with pytest.raises(error) as err:
        import_hdf5(path, dst, progress=False, **kwargs)
    assert isinstance(err.value, LifdError)
    for word in words:
        assert word in str(err.value), (word, str(err.value))
    assert not dst.exists()


def test_missing_file(tmp_path: Path) -> None:
    assert_refused(tmp_path / "nope.hdf5", tmp_path / "s", StoreIOError, "nope.hdf5")
    with pytest.raises(OSError, match="no such file"):
        import_hdf5(tmp_path / "nope.hdf5", tmp_path / "s", progress=False)


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    (tmp_path / "dir.hdf5").mkdir()
    assert_refused(tmp_path / "dir.hdf5", tmp_path / "s", StoreIOError, "directory")


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "text.hdf5"
    path.write_text("just some text, not HDF5\n" * 100)
    assert_refused(path, tmp_path / "s", InvalidInputError, "not an HDF5 file")


def test_truncated_hdf5(libero: Path, tmp_path: Path) -> None:
    whole = libero.read_bytes()
    for k, size in enumerate((len(whole) // 2, 4096)):
        cut = tmp_path / f"cut{k}.hdf5"
        cut.write_bytes(whole[:size])
        assert_refused(cut, tmp_path / f"s{k}", StoreIOError, f"cut{k}.hdf5")


def test_no_data_group(tmp_path: Path) -> None:
    path = tmp_path / "f.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("demos")
    assert_refused(path, tmp_path / "s", InvalidInputError, "'data' group", "f.hdf5")


def test_no_demos(tmp_path: Path) -> None:
    path = tmp_path / "f.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["total"] = 0
    assert_refused(path, tmp_path / "s", InvalidInputError, "no demo_<i> groups")


def test_inconsistent_obs_keys(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        del f["data/demo_7/obs/eye_in_hand_rgb"]
        f["data/demo_7/obs/wrist"] = np.zeros((demo_length(7), 2))

    path = make_file(tmp_path / "f.hdf5", n=8, edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_7", "eye_in_hand_rgb", "wrist")
    # Choosing keys every demo has works.
    store = import_hdf5(path, tmp_path / "ok", obs_keys=["agentview_rgb"], progress=False)
    assert len(store) == 8
    # A chosen key a later demo lacks is named.
    assert_refused(
        path,
        tmp_path / "s2",
        InvalidInputError,
        "demo_7",
        "eye_in_hand_rgb",
        obs_keys=["eye_in_hand_rgb"],
    )


def test_unknown_obs_key(libero: Path, tmp_path: Path) -> None:
    assert_refused(
        libero, tmp_path / "s", InvalidInputError, "'depth'", "demo_0", obs_keys=["depth"]
    )


def test_mismatched_lengths_within_a_demo(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        del f["data/demo_4/obs/joint_states"]
        f["data/demo_4/obs/joint_states"] = np.zeros((demo_length(4) + 1, 7))

    path = make_file(tmp_path / "f.hdf5", edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_4", "obs/joint_states", "steps")


def test_mismatched_actions_length(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        del f["data/demo_2/actions"]
        f["data/demo_2/actions"] = np.zeros((demo_length(2) - 1, 7), np.float32)

    path = make_file(tmp_path / "f.hdf5", edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_2", "actions")


def test_num_samples_disagrees(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        f["data/demo_9"].attrs["num_samples"] = 99

    path = make_file(tmp_path / "f.hdf5", edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_9", "num_samples = 99")


def test_other_per_step_shape_or_dtype(tmp_path: Path) -> None:
    def shape(f: h5py.File) -> None:
        del f["data/demo_3/obs/agentview_rgb"]
        f["data/demo_3/obs/agentview_rgb"] = np.zeros((demo_length(3), 4, 4, 3), np.uint8)

    def dtype(f: h5py.File) -> None:
        del f["data/demo_3/actions"]
        f["data/demo_3/actions"] = np.zeros((demo_length(3), 7), np.float64)

    p1 = make_file(tmp_path / "a.hdf5", n=5, edit=shape)
    assert_refused(
        p1, tmp_path / "s", InvalidInputError, "demo_3", "obs/agentview_rgb", "(4, 4, 3)"
    )
    p2 = make_file(tmp_path / "b.hdf5", n=5, edit=dtype)
    assert_refused(p2, tmp_path / "s", InvalidInputError, "demo_3", "actions", "float64")


def test_rewards_in_some_demos_only(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        del f["data/demo_5/rewards"]

    path = make_file(tmp_path / "f.hdf5", n=6, edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_5", "rewards")


@pytest.mark.parametrize(
    ("value", "what"),
    [
        (lambda t: np.zeros((t, 2), np.complex64), "complex64"),
        (lambda t: np.array([b"abc"] * t), "S3"),
        (lambda t: np.array(["text"] * t, dtype=h5py.string_dtype()), "strings"),
        (lambda t: np.zeros(t, np.uint64), "uint64"),
        (lambda t: np.zeros(t, [("a", "<f4"), ("b", "<i4")]), "'a'"),
    ],
)
def test_unsupported_dtypes(tmp_path: Path, value: Callable[[int], np.ndarray], what: str) -> None:
    def edit(f: h5py.File) -> None:
        for i in range(2):
            f[f"data/demo_{i}/obs/weird key"] = value(demo_length(i))

    path = make_file(tmp_path / "f.hdf5", n=2, edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_0", "obs/weird key", what)
    # Without the key the file imports.
    ok = import_hdf5(path, tmp_path / "ok", obs_keys=["joint_states"], progress=False)
    assert len(ok) == 2


def test_unsupported_dtype_in_actions(tmp_path: Path) -> None:
    def edit(f: h5py.File) -> None:
        for i in range(2):
            del f[f"data/demo_{i}/actions"]
            f[f"data/demo_{i}/actions"] = np.zeros((demo_length(i), 7), np.complex128)

    path = make_file(tmp_path / "f.hdf5", n=2, edit=edit)
    assert_refused(path, tmp_path / "s", InvalidInputError, "demo_0", "actions", "complex128")


def test_structural_errors(tmp_path: Path) -> None:
    def no_actions(f: h5py.File) -> None:
        del f["data/demo_1/actions"]

    def scalar(f: h5py.File) -> None:
        del f["data/demo_0/rewards"]
        f["data/demo_0/rewards"] = 1.0

    def empty(f: h5py.File) -> None:
        g = f["data/demo_1"]
        for key in list(g):
            del g[key]
        g.attrs["num_samples"] = 0
        g["actions"] = np.zeros((0, 7), np.float32)
        g["rewards"] = np.zeros(0)
        g["dones"] = np.zeros(0, np.uint8)
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            g[f"obs/{key}"] = np.zeros((0, 8, 8, 3), np.uint8)
        g["obs/joint_states"] = np.zeros((0, 7))
        g["obs/ee-pos"] = np.zeros((0, 3), np.float32)

    def no_states(f: h5py.File) -> None:
        del f["data/demo_1/states"]

    cases: list[tuple[Callable[[h5py.File], None], tuple[str, ...], dict[str, Any]]] = [
        (no_actions, ("demo_1", "actions", "missing"), {}),
        (scalar, ("demo_0", "rewards", "scalar"), {}),
        (empty, ("demo_1", "no steps"), {}),
        (no_states, ("demo_1", "states", "missing"), {"include_states": True}),
    ]
    for k, (edit, words, kwargs) in enumerate(cases):
        path = make_file(tmp_path / f"f{k}.hdf5", n=3, edit=edit)
        assert_refused(path, tmp_path / f"s{k}", InvalidInputError, *words, **kwargs)
    # Without include_states, demo_1's missing states do not matter.
    path = make_file(tmp_path / "g.hdf5", n=3, edit=no_states)
    assert len(import_hdf5(path, tmp_path / "g", progress=False)) == 3


def test_rewards_and_dones_one_per_step(tmp_path: Path) -> None:
    def column(f: h5py.File) -> None:
        for i in range(2):
            r = f[f"data/demo_{i}/rewards"][()]
            del f[f"data/demo_{i}/rewards"]
            f[f"data/demo_{i}/rewards"] = r[:, None]

    def wide(f: h5py.File) -> None:
        for i in range(2):
            del f[f"data/demo_{i}/dones"]
            f[f"data/demo_{i}/dones"] = np.zeros((demo_length(i), 2), np.uint8)

    p1 = make_file(tmp_path / "a.hdf5", n=2, edit=column)
    store = import_hdf5(p1, tmp_path / "a", progress=False)
    assert {f.name: f for f in store.fields}["reward"] == Field("reward", "f64", ())
    assert same_bytes(store.episode(1)["reward"], demo_arrays(1)["rewards"])
    p2 = make_file(tmp_path / "b.hdf5", n=2, edit=wide)
    assert_refused(p2, tmp_path / "b", InvalidInputError, "demo_0", "dones", "expected (T,)")


def test_obs_keys_must_be_a_sequence(libero: Path, tmp_path: Path) -> None:
    assert_refused(libero, tmp_path / "s", InvalidInputError, "string", obs_keys="agentview_rgb")


def test_field_name_collision_and_length(tmp_path: Path) -> None:
    def collide(f: h5py.File) -> None:
        for i in range(2):
            f[f"data/demo_{i}/obs/ee_pos"] = np.zeros((demo_length(i), 3))

    def long(f: h5py.File) -> None:
        for i in range(2):
            f[f"data/demo_{i}/obs/" + "k" * 61] = np.zeros(demo_length(i))

    p1 = make_file(tmp_path / "a.hdf5", n=2, edit=collide)
    assert_refused(p1, tmp_path / "s", InvalidInputError, "'ee-pos'", "'ee_pos'", "obs_ee_pos")
    p2 = make_file(tmp_path / "b.hdf5", n=2, edit=long)
    assert_refused(p2, tmp_path / "s", InvalidInputError, "k" * 61, "64")


def test_non_empty_destination(libero: Path, tmp_path: Path) -> None:
    dst = tmp_path / "busy"
    dst.mkdir()
    (dst / "keep.txt").write_text("mine")
    with pytest.raises(StoreStateError):
        import_hdf5(libero, dst, progress=False)
    assert listing(dst) == ["keep.txt"]


# --- export --------------------------------------------------------------------------------

STORE_FIELDS = (
    Field("rgb", "u8", (8, 8, 3)),
    Field("obs_joint", "f64", (7,)),
    Field("lst", "f16", (4, 4)),
    Field("action", "f32", (7,)),
    Field("reward", "f32", ()),
    Field("done", "bool", ()),
    Field("state", "f64", (5,)),
)


def store_episode(fields: tuple[Field, ...], t: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for f in fields:
        shape = (t, *f.shape)
        if f.dtype == "bool":
            out[f.name] = rng.random(shape) < 0.5
        elif f.dtype == "u8":
            out[f.name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            out[f.name] = rng.standard_normal(shape).astype(f.numpy_dtype)
    return out


def store_meta(i: int) -> dict[str, Any]:
    return {
        "task": "OM",
        "seed": i,
        "success": i == 1,
        "score": 0.25 * i,
        "big": 2**63 + i,  # beyond int64: kept in lifd_meta
        "camera": {"fov": 45.0, "pose": [1, 2, 3]},
        "pose": [0.5, 1.5],
        "tags": ["a", "b"],
        "nothing": None,
        "empty": [],
        "a/b": "slash",
        "lifd_meta": "user value",
    }


def make_store(path: Path, fields: tuple[Field, ...] = STORE_FIELDS, n: int = 3) -> EpisodeStore:
    store = EpisodeStore.create(path, fields)
    for i in range(n):
        store.begin_episode(store_meta(i))
        store.extend(store_episode(fields, 4 + i, seed=i))
        store.end_episode()
    store.close()
    return store


def test_export_structure(tmp_path: Path) -> None:
    store = make_store(tmp_path / "store")
    out = tmp_path / "out.hdf5"
    export_hdf5(store, out)
    with h5py.File(out) as f:
        assert list(f) == ["data"]
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1", "demo_2"]
        assert int(data.attrs["total"]) == 4 + 5 + 6
        assert "env_args" not in data.attrs
        for i in range(3):
            want = store_episode(STORE_FIELDS, 4 + i, seed=i)
            g = data[f"demo_{i}"]
            assert sorted(g) == ["actions", "dones", "obs", "rewards", "states"]
            assert sorted(g["obs"]) == ["joint", "lst", "rgb"]
            assert same_bytes(g["obs/rgb"][()], want["rgb"])
            assert same_bytes(g["obs/joint"][()], want["obs_joint"])
            assert same_bytes(g["obs/lst"][()], want["lst"])
            assert same_bytes(g["actions"][()], want["action"])
            assert same_bytes(g["rewards"][()], want["reward"])
            assert same_bytes(g["dones"][()], want["done"])
            assert same_bytes(g["states"][()], want["state"])
            attrs = g.attrs
            assert int(attrs["num_samples"]) == 4 + i
            assert attrs["task"] == "OM"
            assert int(attrs["seed"]) == i
            assert bool(attrs["success"]) is (i == 1)
            assert float(attrs["score"]) == 0.25 * i
            assert attrs["pose"].tolist() == [0.5, 1.5]
            assert isinstance(attrs["nothing"], h5py.Empty)  # None: an empty attribute
            packed = json.loads(attrs["lifd_meta"])
            assert packed == {
                "big": 2**63 + i,
                "camera": {"fov": 45.0, "pose": [1, 2, 3]},
                "tags": ["a", "b"],
                "empty": [],
                "a/b": "slash",
                "lifd_meta": "user value",
            }


def test_export_selected_obs_and_fields(tmp_path: Path) -> None:
    store = make_store(tmp_path / "store", n=2)
    out = tmp_path / "out.hdf5"
    export_hdf5(store, out, obs_fields=["obs_joint", "state"], action_field="action")
    with h5py.File(out) as f:
        g = f["data/demo_1"]
        assert sorted(g["obs"]) == ["joint", "state"]
        assert "states" not in g  # state went to obs, as asked
    export_hdf5(store, out, obs_fields=[], reward_field=None, done_field=None)
    with h5py.File(out) as f:
        g = f["data/demo_1"]
        assert list(g["obs"]) == []
        assert same_bytes(g["rewards"][()], np.zeros(5))
        assert same_bytes(g["dones"][()], np.array([0, 0, 0, 0, 1], np.int64))
        assert same_bytes(g["states"][()], store.episode(1)["state"])


def test_export_synthesizes_rewards_and_dones(tmp_path: Path) -> None:
    fields = (Field("obs_rgb", "u8", (8, 8, 3)), Field("action", "f64", (2,)))
    store = make_store(tmp_path / "store", fields, n=2)
    out = tmp_path / "out.hdf5"
    export_hdf5(store, out)
    with h5py.File(out) as f:
        g = f["data/demo_0"]
        assert sorted(g) == ["actions", "dones", "obs", "rewards"]
        assert list(g["obs"]) == ["rgb"]
        assert same_bytes(g["rewards"][()], np.zeros(4, np.float64))
        assert same_bytes(g["dones"][()], np.array([0, 0, 0, 1], np.int64))


def test_export_bad_arguments(tmp_path: Path) -> None:
    store = make_store(tmp_path / "store", n=1)
    out = tmp_path / "out.hdf5"
    with pytest.raises(UnknownFieldError, match="'act'"):
        export_hdf5(store, out, action_field="act")
    with pytest.raises(UnknownFieldError, match="'rew'"):
        export_hdf5(store, out, reward_field="rew")
    with pytest.raises(UnknownFieldError, match="'nope'"):
        export_hdf5(store, out, obs_fields=["rgb", "nope"])
    with pytest.raises(InvalidInputError, match="'action'"):
        export_hdf5(store, out, obs_fields=["action"])
    with pytest.raises(InvalidInputError, match="two roles"):
        export_hdf5(store, out, reward_field="action")
    with pytest.raises(InvalidInputError, match="duplicates"):
        export_hdf5(store, out, obs_fields=["rgb", "rgb"])
    with pytest.raises(InvalidInputError, match="sequence"):
        export_hdf5(store, out, obs_fields="rgb")
    clash = make_store(
        tmp_path / "clash",
        (Field("rgb", "u8", (2,)), Field("obs_rgb", "u8", (2,)), Field("action", "f32", (1,))),
        n=1,
    )
    with pytest.raises(InvalidInputError, match="obs/rgb"):
        export_hdf5(clash, out)
    with pytest.raises(StoreIOError):
        export_hdf5(store, tmp_path / "no" / "such" / "dir.hdf5")
    assert not out.exists()


def test_export_empty_store(tmp_path: Path) -> None:
    store = EpisodeStore.create(tmp_path / "store", [Field("action", "f32", (2,))])
    out = tmp_path / "out.hdf5"
    export_hdf5(store, out)
    with h5py.File(out) as f:
        assert list(f["data"]) == []
        assert int(f["data"].attrs["total"]) == 0


# --- round trips ---------------------------------------------------------------------------


def test_round_trip_file_store_file_store(libero: Path, tmp_path: Path) -> None:
    a = import_hdf5(libero, tmp_path / "a", include_states=True, progress=False)
    out = tmp_path / "exported.hdf5"
    export_hdf5(a, out)

    # The exported file is a robomimic/LIBERO file again.
    with h5py.File(libero) as src, h5py.File(out) as f:
        assert int(f["data"].attrs["total"]) == int(src["data"].attrs["total"])
        assert json.loads(f["data"].attrs["env_args"]) == ENV_ARGS
        for key, value in FILE_ATTRS.items():
            assert f["data"].attrs[key] == value
        for key in ("train", "valid"):
            assert sorted(f[f"mask/{key}"][()].tolist()) == sorted(src[f"mask/{key}"][()].tolist())
        for i in range(N_DEMOS):
            g, s = f[f"data/demo_{i}"], src[f"data/demo_{i}"]
            for path in ("actions", "rewards", "dones", "states", "obs/agentview_rgb"):
                assert same_bytes(g[path][()], s[path][()]), (i, path)
            assert same_bytes(g["obs/ee_pos"][()], s["obs/ee-pos"][()])
            assert np.array_equal(g.attrs["init_state"], s.attrs["init_state"])
            assert g.attrs["model_file"] == s.attrs["model_file"]
            assert int(g.attrs["num_samples"]) == int(s.attrs["num_samples"])
            assert "lifd_meta" not in g.attrs  # every value fitted an attribute

    b = import_hdf5(out, tmp_path / "b", include_states=True, progress=False)
    assert b.fields == a.fields
    assert b.lengths.tolist() == a.lengths.tolist()
    for i in range(N_DEMOS):
        for name in (f.name for f in a.fields):
            assert same_bytes(b.episode(i)[name], a.episode(i)[name]), (i, name)
        want = a.meta(i)
        got = b.meta(i)
        assert got["source"] == "exported.hdf5"
        assert {**got, "source": want["source"]} == want


def test_round_trip_store_file_store(tmp_path: Path) -> None:
    fields = (
        Field("obs_rgb", "u8", (8, 8, 3)),
        Field("obs_pose", "f64", (3, 2), allow_nan=True),
        Field("obs_count", "i64", ()),
        Field("obs_idx", "i32", (2,)),
        Field("obs_lst", "f16", (4,)),
        Field("obs_mask", "bool", (3,)),
        Field("action", "f32", (7,)),
        Field("reward", "f64", ()),
        Field("done", "bool", ()),
    )
    a = EpisodeStore.create(tmp_path / "a", fields)
    rng = np.random.default_rng(5)
    for i in range(4):
        data = store_episode(fields, 3 + i, seed=10 + i)
        data["obs_count"] = rng.integers(-(2**63), 2**63 - 1, size=3 + i, dtype=np.int64)
        data["obs_idx"] = rng.integers(-(2**31), 2**31 - 1, size=(3 + i, 2), dtype=np.int32)
        data["obs_pose"][0, 0, 0] = np.nan
        a.begin_episode(store_meta(i) | {"filter_keys": ["train"] if i else ["valid", "hard"]})
        a.extend(data)
        a.end_episode()
    a.close()

    out = tmp_path / "out.hdf5"
    export_hdf5(a, out)
    with h5py.File(out) as f:
        assert sorted(f["mask"]) == ["hard", "train", "valid"]
        assert f["mask/train"][()].tolist() == [b"demo_1", b"demo_2", b"demo_3"]
    b = import_hdf5(out, tmp_path / "b", allow_nan=True, progress=False)
    assert [f.name for f in b.fields] == [
        "obs_count",
        "obs_idx",
        "obs_lst",
        "obs_mask",
        "obs_pose",
        "obs_rgb",
        "action",
        "reward",
        "done",
    ]
    by_name = {f.name: f for f in b.fields}
    for f in fields:
        assert by_name[f.name].dtype == f.dtype
        assert by_name[f.name].shape == f.shape
    for i in range(4):
        for f in fields:
            assert same_bytes(b.episode(i)[f.name], a.episode(i)[f.name]), (i, f.name)
        want = a.meta(i) | {"num_samples": 3 + i, "source": "out.hdf5", "demo": f"demo_{i}"}
        want["filter_keys"] = sorted(want["filter_keys"])
        assert b.meta(i) == want


# --- atomic export -------------------------------------------------------------------------


def test_export_failure_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = make_store(tmp_path / "store")
    target = tmp_path / "out"
    target.mkdir()
    dst = target / "demos.hdf5"
    real = h5._write_demo
    calls = []

    def failing(*args: Any, **kwargs: Any) -> None:
        calls.append(args[1])
        if len(calls) == 2:
            raise RuntimeError("disk on fire")
        real(*args, **kwargs)

    monkeypatch.setattr(h5, "_write_demo", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        export_hdf5(store, dst)
    assert calls == ["demo_0", "demo_1"]
    assert listing(target) == []  # neither dst nor the temporary file

    # An existing file is kept, unchanged, when the export fails.
    monkeypatch.setattr(h5, "_write_demo", real)
    export_hdf5(store, dst)
    before = dst.read_bytes()
    calls.clear()
    monkeypatch.setattr(h5, "_write_demo", failing)
    with pytest.raises(RuntimeError):
        export_hdf5(store, dst)
    assert listing(target) == ["demos.hdf5"]
    assert dst.read_bytes() == before

    # h5py's own errors become StoreIOError, also without leftovers.
    def h5_error(*args: Any, **kwargs: Any) -> None:
        raise OSError("Unable to create dataset")

    monkeypatch.setattr(h5, "_write_demo", h5_error)
    with pytest.raises(StoreIOError, match="Unable to create dataset"):
        export_hdf5(store, dst)
    assert listing(target) == ["demos.hdf5"]
    assert dst.read_bytes() == before


def test_export_replaces_existing_file(tmp_path: Path) -> None:
    dst = tmp_path / "demos.hdf5"
    dst.write_bytes(b"old junk")
    export_hdf5(make_store(tmp_path / "store", n=2), dst)
    with h5py.File(dst) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]
    assert listing(tmp_path) == ["demos.hdf5", "store"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(dst.stat().st_mode) == 0o666 & ~umask  # like any new file
