"""Inputs that record which frames a stage function asks for (tests of footprint=)."""


class Reads:
    """An array (its shape and dtype, indexing) that adds the frames (first index) it is
    read at to seen[role]."""

    def __init__(self, a, seen: dict, role: str = ""):
        self.a, self.seen, self.role, self.shape, self.dtype = a, seen, role, a.shape, a.dtype

    def __getitem__(self, k):
        idx = k[0] if isinstance(k, tuple) else k
        got = range(len(self.a))[idx] if isinstance(idx, slice) else [int(idx)]
        self.seen.setdefault(self.role, set()).update(got)
        return self.a[k]
