"""Every dataset reader, fed random bytes, truncations, wrong dtypes and shapes, NaN and inf (issue 29, item 8).

Property: each case either reads a valid dataset or raises :class:`DatasetError` with a message, never another
exception, and a writer that refuses its input leaves nothing behind (no folder, no temporary one).
"""

from __future__ import annotations

import json
import pathlib
import shutil
import tempfile

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sb3_bcq.common import DatasetError, read_dataset
from sb3_bcq.common.buffers import NPZ_NAME, PICKLE_NAME, PROVENANCE_NAME
from sb3_bcq.datasets import from_arrays, import_npz, load_dataset, load_provenance, write_dataset

# derandomize: the same examples at every run, so that CI cannot flake; a run with derandomize=False (and more
# examples) looks further, as it did when these tests were written.
FUZZ = settings(
    max_examples=30,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
N = 12
FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def valid_arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    terminals = np.zeros(N)
    terminals[5] = 1.0
    return {
        "observations": rng.normal(size=(N, 3)),
        "actions": rng.uniform(-2.0, 2.0, size=(N, 1)),
        "rewards": rng.normal(size=N),
        "next_observations": rng.normal(size=(N, 3)),
        "terminals": terminals,
        "timeouts": np.zeros(N),
        "action_low": np.array([-2.0]),
        "action_high": np.array([2.0]),
    }


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A valid dataset folder: the .npz, the pickle and the provenance with their checksums."""
    arrays = valid_arrays(np.random.default_rng(0))
    data = from_arrays(
        **{k: arrays[k] for k in FIELDS},
        action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32),
        env_id="Pendulum-v1",
    )
    return write_dataset(tmp_path_factory.mktemp("valid") / "data", data.buffer, data.provenance, data.extras)


def damaged_copy(folder: pathlib.Path, name: str, content: bytes) -> pathlib.Path:
    copy = pathlib.Path(tempfile.mkdtemp()) / "data"
    shutil.copytree(folder, copy)
    (copy / name).write_bytes(content)
    return copy


def reads_or_refuses(read, *args, **kwargs) -> None:
    try:
        read(*args, **kwargs)
    except DatasetError as error:
        assert str(error), "a DatasetError without a message"


@FUZZ
@given(name=st.sampled_from([NPZ_NAME, PROVENANCE_NAME]), content=st.binary(max_size=300))
def test_a_folders_file_of_random_bytes(folder, name, content):
    damaged = damaged_copy(folder, name, content)
    try:
        reads_or_refuses(read_dataset, damaged)
        with pytest.raises(DatasetError):  # the checksums recorded in the provenance no longer match (or no JSON)
            load_dataset(damaged)
    finally:
        shutil.rmtree(damaged.parent)


@FUZZ
@given(name=st.sampled_from([NPZ_NAME, PICKLE_NAME, PROVENANCE_NAME]), keep=st.floats(0.0, 0.999))
def test_a_folders_file_truncated(folder, name, keep):
    content = (folder / name).read_bytes()
    damaged = damaged_copy(folder, name, content[: int(len(content) * keep)])
    try:
        if name == PICKLE_NAME:  # read only when asked for, and only the file that was written
            (damaged / NPZ_NAME).unlink()
            with pytest.raises(DatasetError):
                load_dataset(damaged, allow_pickle=True)
            reads_or_refuses(read_dataset, damaged / PICKLE_NAME)
        else:
            reads_or_refuses(read_dataset, damaged)
            with pytest.raises(DatasetError):
                load_dataset(damaged)
    finally:
        shutil.rmtree(damaged.parent)


@FUZZ
@given(content=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_provenance_of_random_bytes_or_text(folder, content):
    damaged = damaged_copy(folder, PROVENANCE_NAME, content)
    try:
        reads_or_refuses(load_provenance, damaged)
    finally:
        shutil.rmtree(damaged.parent)


@FUZZ
@given(record=st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8), st.lists, max_leaves=5))
def test_provenance_that_is_json_of_the_wrong_shape(folder, record):
    damaged = damaged_copy(folder, PROVENANCE_NAME, json.dumps({"env_id": record}).encode())
    try:
        reads_or_refuses(read_dataset, damaged)
    finally:
        shutil.rmtree(damaged.parent)


BAD_VALUES = st.sampled_from([np.nan, np.inf, -np.inf, 1e39])
DTYPES = st.sampled_from(["float32", "float64", "int64", "bool", "complex64", "U3", "uint8"])


@st.composite
def broken_arrays(draw: st.DrawFn) -> dict[str, np.ndarray]:
    """Valid arrays with one to three of them broken: a value, a dtype, a shape, a length, or missing."""
    arrays = valid_arrays(np.random.default_rng(draw(st.integers(0, 100))))
    for name in draw(st.lists(st.sampled_from(sorted(arrays)), min_size=1, max_size=3, unique=True)):
        how = draw(st.sampled_from(["value", "dtype", "shape", "length", "missing"]))
        values = arrays[name]
        if how == "value" and values.size:
            values = values.astype(np.float64)
            values.reshape(-1)[draw(st.integers(0, values.size - 1))] = draw(BAD_VALUES)
        elif how == "dtype":
            try:
                values = values.astype(draw(DTYPES))
            except (ValueError, OverflowError):
                values = np.array(["x"] * values.size).reshape(values.shape)
        elif how == "shape":
            values = values.reshape(-1)[: draw(st.integers(0, values.size))].reshape(-1, 1, 1)
        elif how == "length":
            values = values[: draw(st.integers(0, len(values)))]
        elif how == "missing":
            del arrays[name]
            continue
        arrays[name] = values
    return arrays


@FUZZ
@given(arrays=broken_arrays())
def test_import_npz_of_broken_arrays(tmp_path, arrays):
    work = pathlib.Path(tempfile.mkdtemp(dir=tmp_path))
    np.savez(work / "logged.npz", **arrays)
    try:
        import_npz(work / "logged.npz", work / "out")
    except DatasetError as error:
        assert str(error)
        assert sorted(p.name for p in work.iterdir()) == ["logged.npz"]  # nothing written, nothing half-written
    else:
        assert read_dataset(work / "out").buffer.pos == 0  # a full buffer of the valid arrays


@FUZZ
@given(content=st.binary(max_size=400), keep=st.floats(0.0, 1.0))
def test_import_npz_of_random_or_truncated_bytes(tmp_path, content, keep):
    work = pathlib.Path(tempfile.mkdtemp(dir=tmp_path))
    np.savez(work / "valid.npz", **valid_arrays(np.random.default_rng(1)))
    valid = (work / "valid.npz").read_bytes()
    for data in (content, valid[: int(len(valid) * keep)]):
        (work / "logged.npz").write_bytes(data)
        reads_or_refuses(import_npz, work / "logged.npz", work / "out", overwrite=True)
    assert not any(p.name.startswith(".") for p in work.iterdir())  # no temporary folder left behind


@FUZZ
@given(arrays=broken_arrays())
def test_from_arrays_of_broken_arrays(arrays):
    arguments = {name: arrays[name] for name in FIELDS if name in arrays}
    if not set(FIELDS[:5]) <= set(arguments):
        return  # a missing argument is Python's TypeError, not a data problem
    reads_or_refuses(from_arrays, **arguments)


@pytest.fixture
def minari_folder(tmp_path, monkeypatch) -> pathlib.Path:
    pytest.importorskip("minari")
    from sb3_bcq.datasets import export_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    arrays = valid_arrays(np.random.default_rng(2))
    data = from_arrays(**{k: arrays[k] for k in FIELDS}, env_id="Pendulum-v1")
    source = write_dataset(tmp_path / "data", data.buffer, data.provenance, data.extras)
    export_minari(source, "sb3_bcq/fuzz-v0")
    (folder,) = (tmp_path / "minari").rglob("main_data.hdf5")
    return folder


@settings(max_examples=15, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(keep=st.floats(0.0, 0.999), noise=st.binary(min_size=1, max_size=64))
def test_minari_import_of_a_damaged_file(minari_folder, keep, noise):
    from sb3_bcq.datasets import load_minari

    content = minari_folder.read_bytes()
    try:
        minari_folder.write_bytes(content[: int(len(content) * keep)] + noise)
        reads_or_refuses(load_minari, "minari:sb3_bcq/fuzz-v0")
        reads_or_refuses(read_dataset, "minari:sb3_bcq/fuzz-v0")
    finally:
        minari_folder.write_bytes(content)


@pytest.mark.parametrize("dtype", ["U3", "complex64", "datetime64[s]"])
def test_arrays_that_are_not_real_numbers(dtype):
    """Found by the fuzzing above: string actions reached numpy's minimum, which raised its own error."""
    arrays = valid_arrays(np.random.default_rng(0))
    arrays["actions"] = arrays["actions"].astype(dtype) if dtype != "datetime64[s]" else np.zeros((N, 1), dtype)
    with pytest.raises(DatasetError, match="actions hold"):
        from_arrays(**{k: arrays[k] for k in FIELDS})
