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


def test_klt_through_the_memo_tracks_again_only_the_steps_next_to_a_changed_frame(tmp_path):
    """klt_track with a memo gives what it gives without; a frame whose key changed while
    its content did not (an edit away from the points) recomputes the two steps that read it,
    the same points come out, and every later step is taken from the memo again."""
    import cv2

    from stages.geometry._track import klt_track

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (160, 200)).astype(np.float32), (0, 0), 2.0)
    frames = []
    for t in range(10):
        M = np.float32([[1, 0, 1.5 * t], [0, 1, 0.5 * t]])
        g = cv2.warpAffine(base, M, (200, 160), borderMode=cv2.BORDER_REFLECT)
        frames.append(np.repeat(np.clip(g, 0, 255).astype(np.uint8)[..., None], 3, axis=2))
    pts = np.array([[60.0, 50], [90, 70], [120, 90], [70, 110]])
    kw = dict(win=15, guide="dis", highpass=3.0)
    ref = klt_track(frames, 3, pts, **kw)
    keys = [f"k{t}" for t in range(10)]
    first = Memo(tmp_path / "a")
    got = klt_track(frames, 3, pts, memo=first, frame_keys=keys, **kw)
    assert first.misses == 9 and first.hits == 0
    for x, y in zip(ref, got):
        np.testing.assert_array_equal(x, y)
    keys[6] = "k6-edited"
    again = Memo(tmp_path / "b", tmp_path / "a")
    got = klt_track(frames, 3, pts, memo=again, frame_keys=keys, **kw)
    assert (again.misses, again.hits) == (2, 7)       # steps 5 -> 6 and 6 -> 7
    for x, y in zip(ref, got):
        np.testing.assert_array_equal(x, y)
