"""Local data only: the Hugging Face hub is never contacted at run time."""

import os


def stay_offline() -> None:
    """Make lerobot / huggingface_hub treat the hub as unreachable, unless the user set it otherwise.

    huggingface_hub reads `HF_HUB_OFFLINE` when it is first imported, so call this before anything that
    imports lerobot. Without it a missing local file becomes a hub download attempt instead of an error.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
