"""Messages for a serial port that cannot be opened: which port, why, and what to try
(the right name from the ports this computer has, permissions, or an emulator)."""
from __future__ import annotations

import errno
import os

__all__ = ["port_name", "open_failure", "available_ports"]


def port_name(port):
    """A device path or pyserial URL as a string (``pathlib.Path`` objects are fine)."""
    return os.fspath(port) if isinstance(port, os.PathLike) else port


def available_ports() -> list:
    """The serial ports pyserial finds on this computer (device paths)."""
    try:
        from serial.tools import list_ports

        return sorted(p.device for p in list_ports.comports())
    except Exception:                                   # listing is only a hint
        return []


def _listing() -> str:
    ports = available_ports()
    if not ports:
        return ("no serial ports were found on this computer: is the USB adapter plugged in? "
                "(python -m serial.tools.list_ports -v lists them)")
    shown = ", ".join(ports[:8]) + (f" and {len(ports) - 8} more" if len(ports) > 8 else "")
    return (f"the serial ports on this computer are {shown} (python -m serial.tools.list_ports -v "
            f"describes them)")


def open_failure(device: str, port, err, emulator: str) -> str:
    """The message for ``err`` raised while opening ``device``'s ``port``."""
    code, text = getattr(err, "errno", None), str(err)
    if code == errno.ENOENT or "No such file" in text:
        why, todo = "there is no such port", f"check the name; {_listing()}"
    elif code in (errno.EACCES, errno.EPERM) or "Permission denied" in text:
        why, todo = ("permission denied", "on Linux, join the group that owns the port (usually "
                     "dialout: sudo usermod -aG dialout $USER, then log in again)")
    elif code == errno.EBUSY or "busy" in text.lower():
        why, todo = "the port is in use", "close the program (or other notebook kernel) that has it open"
    elif code == errno.ENOTTY or "Inappropriate ioctl" in text:
        why, todo = "it is not a serial port", f"check the name; {_listing()}"
    else:
        why, todo = "it could not be opened", f"check the name; {_listing()}"
    return (f"cannot open the {device}'s port {port!r} ({why}: {text}): {todo}; to work without the "
            f"hardware, use {emulator}")
