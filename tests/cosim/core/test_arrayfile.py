import numpy as np
import pytest

from cosim.core.arrayfile import read_arrays, write_arrays


def arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {"queries": rng.standard_normal((150, 256)).astype(np.float32),
            "boxes": rng.standard_normal((7, 7)),                       # float64, odd byte count
            "mask": rng.random(13) > 0.5, "ids": np.array(["veh0", "bus12", ""]),
            "frame": np.array(41), "time_s": np.array(4.1), "empty": np.zeros((0, 8), np.float32),
            "index": np.arange(5, dtype=np.int64)[::-1]}                # not contiguous


def test_every_array_comes_back_with_its_dtype_shape_and_bytes(tmp_path):
    path = tmp_path / "frame.arrays"
    written = arrays()
    write_arrays(path, written)
    back = read_arrays(path)
    assert list(back) == list(written)
    for name, a in written.items():
        assert back[name].dtype == a.dtype and back[name].shape == a.shape, name
        assert np.array_equal(back[name], a), name
        assert type(back[name]) is np.ndarray
    assert int(back["frame"]) == 41 and str(back["ids"][1]) == "bus12"


def test_a_read_array_can_be_changed_without_changing_the_file(tmp_path):
    path = tmp_path / "frame.arrays"
    write_arrays(path, arrays())
    before = path.read_bytes()
    back = read_arrays(path)
    back["queries"][0, 0] = 123.0
    assert back["queries"][0, 0] == 123.0 and path.read_bytes() == before
    assert read_arrays(path)["queries"][0, 0] == arrays()["queries"][0, 0]


@pytest.mark.parametrize("cut", [0, 10, 500, -64])
def test_a_short_or_foreign_file_is_refused(tmp_path, cut):
    path = tmp_path / "frame.arrays"
    write_arrays(path, arrays())
    data = path.read_bytes()
    path.write_bytes(data[:cut] if cut >= 0 else data[:cut - 40_000])
    with pytest.raises(ValueError):
        read_arrays(path)


def test_another_format_is_refused(tmp_path):
    path = tmp_path / "frame.npz"
    np.savez(path, a=np.arange(3))
    with pytest.raises(ValueError, match="not an array file"):
        read_arrays(path)
    with pytest.raises(ValueError, match="objects"):
        write_arrays(tmp_path / "x.arrays", {"o": np.array([object()])})
