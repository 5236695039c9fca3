"""User-facing errors. The CLI prints ``error: <message>`` on one line and exits with code 2."""


class FsI2PError(Exception):
    """An error caused by the user's input or environment (bad file, bad value, missing folder).

    Raise it with a message that names the offending thing, e.g. ``FsI2PError(f"{path}: not a 16-bit PNG")``.
    """


def require(condition: bool, message: str) -> None:
    """Raise :class:`FsI2PError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise FsI2PError(message)
