"""Small helpers for one-line messages: the errors the libraries raise (model folders,
devices) and the summary of the frames where the bracelet is hidden. No numpy: `flow run`
prints that summary on a cached run."""

from __future__ import annotations


def one_line(e: BaseException) -> str:
    """The first line of an exception's message (its class name when the message is empty),
    for quoting a library's error inside one of ours."""
    s = str(e).strip()
    return s.splitlines()[0] if s else type(e).__name__


def torch_device(device, what: str, error: type[ValueError]):
    """``torch.device(device)``, or ``error`` naming ``what`` (e.g. "CLIP model") when it is
    not a torch device or asks for CUDA where there is none. Imports torch."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise error(f"{what} device {device!r} is not a torch device") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise error(f"{what} device {device!r} requested but CUDA is not available")
    return dev


def hidden_summary(hidden: list[dict]) -> str:
    """'hidden in frames 34-40: wrist out of view; 50: tracking lost' (or '')."""
    if not hidden:
        return ""
    parts = []
    for h in hidden:
        a, b = h["frames"]
        parts.append(f"{a}" + (f"-{b}" if b != a else "") + f": {h['why']}")
    n = sum(h["frames"][1] - h["frames"][0] + 1 for h in hidden)
    return f"bracelet hidden in {n} frame(s), " + "; ".join(parts)
