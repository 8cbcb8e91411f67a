"""The artifact store over zarr v3: artifacts, chunk completion, locks, input hashing, gc."""

from .artifact import Artifact, ArraySpec, Store, array_digest
from .gc import GcRefused, GcReport, NotAStore, collect
from .hashing import FileHashCache, UnhashableError, tokenize
from .lock import ArtifactLock, LockTimeout, is_locked

__all__ = ["Artifact", "ArraySpec", "Store", "array_digest", "GcRefused", "GcReport",
           "NotAStore", "collect", "FileHashCache", "UnhashableError", "tokenize",
           "ArtifactLock", "LockTimeout", "is_locked"]
