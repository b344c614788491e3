"""Loading checkpoint files a user may have been handed: tensors and plain containers only, never code.

Every `.pt` this project reads goes through `load_checkpoint`, which uses `torch.load(weights_only=True)`
(PyTorch's allow-list unpickler: tensors, numbers, strings, lists, dicts) and turns whatever it raises
into one ValueError naming the file and what was expected, so a bad or hostile file is a message.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def load_checkpoint(path: str | os.PathLike[str], what: str, map_location: Any = "cpu") -> Any:
    """The object in `path`, loaded without running any pickled code; `what` names it in errors."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no {what} (not a file)")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - whatever torch raised, the message names the file
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__}: {reason})") from e
