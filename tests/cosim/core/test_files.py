import numpy as np
import pytest

from cosim.core.files import replacing, write_text


def test_a_finished_write_replaces_the_target(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old")
    write_text(path, "new")
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_nothing_behind(tmp_path):
    path = tmp_path / "frame.npz"
    np.savez(path, a=np.arange(3))
    with pytest.raises(RuntimeError), replacing(path) as tmp:
        np.savez(tmp, a=np.arange(5))
        assert tmp.suffix == ".npz" and tmp.exists()   # savez kept the name it was given
        raise RuntimeError("disk full")
    assert np.load(path)["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.npz"]
