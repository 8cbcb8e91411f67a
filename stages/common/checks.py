"""Small helpers for the one-line errors the libraries raise (model folders, devices)."""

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
