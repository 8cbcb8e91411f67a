"""store/memo.py: memoised sub-computations of a whole-clip stage."""

import numpy as np

from store.memo import Memo


def test_memo_computes_once_takes_from_the_previous_folder_and_survives_a_bad_entry(tmp_path):
    calls = []

    def f(x):
        calls.append(x)
        return np.arange(3) * x, np.array([x > 1])

    old = Memo(tmp_path / "old")
    a = old(["f", 2], lambda: f(2))
    b = old(["f", 2], lambda: f(2))                   # its own entry
    assert calls == [2] and np.array_equal(a[0], b[0]) and b[1].dtype == bool
    single = old(["g"], lambda: np.eye(2))
    assert isinstance(single, np.ndarray) and np.array_equal(single, np.eye(2))
    new = Memo(tmp_path / "new", tmp_path / "old")
    c = new(["f", 2], lambda: f(2))                   # the previous artifact's, linked
    assert calls == [2] and np.array_equal(c[0], [0, 2, 4])
    (entry,) = [e for e in (tmp_path / "new").iterdir()]
    assert entry.stat().st_ino == (tmp_path / "old" / entry.name).stat().st_ino
    new(["f", 3], lambda: f(3))                        # another key: computed
    assert calls == [2, 3] and (new.hits, new.misses) == (1, 1)
    entry.write_bytes(b"not an npz")                   # unreadable: computed again
    d = Memo(tmp_path / "new")(["f", 2], lambda: f(2))
    assert calls == [2, 3, 2] and np.array_equal(d[0], [0, 2, 4])
    off = Memo(None)                                   # no folder (object storage)
    off(["f", 2], lambda: f(2))
    off(["f", 2], lambda: f(2))
    assert calls == [2, 3, 2, 2, 2]
