"""Small shared helpers: self-describing JSON files (saved atomically, read with
messages that name the file and say what to do), a fixed-rate pacer, a number check, and
widget callbacks that say when they fail."""
from __future__ import annotations

import argparse
import html
import importlib.util
import json
import math
import numbers
import os
import stat
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["CommandParser", "require_extra", "check_extent", "require_file", "write_json", "read_json", "Pacer", "positive", "whole",
           "widget_action", "status_html"]


def positive(value, name: str, unit: str) -> float:
    """``value`` as a float if it is a finite number > 0, else a ValueError that says so."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive number ({unit}), got {value!r}")
    return x


def whole(value, name: str, least: int = 1, what: str = "") -> int:
    """``value`` as an int if it is a whole number >= ``least`` (2 or 2.0, not True or
    "2"), else a ValueError that says so, ``what`` appended to the name.

    Example
    -------
    >>> whole(3.0, "n")
    3
    >>> whole(0, "n", what=" (poses)")
    Traceback (most recent call last):
    ...
    ValueError: n must be a whole number >= 1 (poses), got 0
    """
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
          and float(value).is_integer() and value >= least)
    if not ok:
        raise ValueError(f"{name} must be a whole number >= {least}{what}, got {value!r}")
    return int(value)


def widget_action(action, report):
    """A widget callback that runs ``action(*args)`` and hands any failure to
    ``report(text)`` (the widget's status line): ipywidgets would otherwise send the
    traceback to JupyterLab's log console, where nobody at the bench sees it.

    Example
    -------
    >>> said = []
    >>> run = widget_action(lambda _: 1 / 0, said.append)
    >>> run(None)
    >>> said
    ['could not do that: ZeroDivisionError: division by zero']
    """
    def run(*args):
        try:
            action(*args)
        except Exception as err:
            report(f"could not do that: {type(err).__name__}: {err}")
    return run


def status_html(text: str, error: bool = False) -> str:
    """``text`` for a widget's status line: escaped, red if it is an error."""
    return f'<span style="color:{"#a00" if error else "#333"}">{html.escape(text)}</span>'


@contextmanager
def replacing(path):
    """Write a file atomically: yields a temporary path beside ``path`` to write to; when
    the block ends it replaces ``path`` (keeping its permissions), and if the block fails
    it is removed, so a write that fails half-way (a full disk, a killed kernel) leaves
    the previous file whole instead of a truncated one."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        if target.exists():
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        os.replace(tmp, target)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def write_json(path, fmt: str, body: dict) -> Path:
    """Write ``{"format": fmt, "version": 1, **body}`` as indented JSON.

    The save is atomic: the text goes to a temporary file beside ``path``, which then
    replaces it, so a save that fails half-way (a full disk, a killed kernel) leaves
    the previous file whole instead of a truncated one."""
    path = Path(path)
    text = json.dumps({"format": fmt, "version": 1, **body}, indent=1)
    if path.is_dir():
        raise IsADirectoryError(f"cannot save to {path}: it is a folder; give a file name, "
                                f"e.g. {path / 'calibration.json'}")
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot save {path}: the folder {folder} does not exist; create it "
                                f"first (Path({str(folder)!r}).mkdir(parents=True)) or check the path")
    try:
        with replacing(path) as tmp, open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    except OSError as err:
        raise OSError(err.errno, f"could not save {path} ({err.strerror or err}); the file there "
                                 f"before, if any, is unchanged") from err
    return path


def require_file(path, what: str, remedy: str) -> Path:
    """``path`` as a Path if it is an existing file; else FileNotFoundError (missing:
    check the path, or ``remedy``) or ValueError (a folder), naming the path."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: check the path (a relative path starts from "
                                f"the current folder, {Path.cwd()}); {remedy}")
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not a foamlab {what}: check the path")
    return path


def read_json(path, fmt: str, what: str, build, remedy: str = "save it again"):
    """Read a file written by :func:`write_json` and ``build(doc)`` from it.

    Every failure names the file, says what is wrong with it and what to do
    (``remedy``, e.g. "re-run the calibration and save it again"), and leaves the file
    as it is: a missing file raises FileNotFoundError; an empty, truncated or garbled
    file, another kind of file, or one with missing or invalid entries raise
    ValueError."""
    path = require_file(path, f"{what} file", f"if there is no such file yet, {remedy}")
    kept = "the file was left as it is"
    data = path.read_bytes()
    if not data.strip():
        raise ValueError(f"{path} is empty ({len(data)} bytes), so it is truncated or not valid JSON "
                         f"(was a save interrupted?): {remedy}; {kept}")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is truncated or not valid JSON: byte {err.object[err.start]:#04x} at "
                         f"position {err.start} is not text, so it is no foamlab {what} file; check "
                         f"the path, or {remedy}; {kept}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        cut = err.pos >= len(text.rstrip()) or err.msg.startswith("Unterminated string")
        why = ("it stops in the middle of the JSON document, as an interrupted save or copy leaves it"
               if cut else f"{err.msg}, line {err.lineno} column {err.colno}")
        raise ValueError(f"{path} is truncated or not valid JSON ({why}): {remedy}; {kept}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path} is not a foamlab {what} file: it holds a JSON {type(doc).__name__}, "
                         f"not an object with \"format\": \"{fmt}\"; check the path; {kept}")
    if doc.get("format") != fmt:
        found = ("it has no \"format\" entry" if "format" not in doc else
                 f"its format is {doc['format']!r}, not {fmt!r}")
        raise ValueError(f"{path} is not a foamlab {what} file ({found}): check the path; {kept}")
    try:
        return build(doc)
    except KeyError as err:
        problem = f"the entry {err} is missing"
    except (TypeError, IndexError, AttributeError) as err:
        problem = f"an entry has the wrong kind of value ({err})"
    except ValueError as err:
        problem = str(err)
    raise ValueError(f"{path} is a damaged foamlab {what} file ({problem}): {remedy}; {kept}")


class Pacer:
    """Keeps a loop at ``rate_hz``: ``wait()`` sleeps until the next tick and returns
    whether the tick was on time. A loop that falls behind by less than ``max_lag``
    periods (a hiccup: the scheduler, a garbage collection) runs its next cycles at once
    until it is back on the schedule, so the average rate holds; one further behind
    restarts the schedule instead of bursting to catch up. ``late`` counts the late
    ticks. ``rate_hz=None`` does not wait at all.

    Example
    -------
    >>> pacer = Pacer(100.0)
    >>> pacer.period
    0.01
    >>> Pacer(0)
    Traceback (most recent call last):
    ...
    ValueError: rate_hz must be a positive number (cycles per second; None runs as fast as possible), got 0
    """

    def __init__(self, rate_hz, max_lag=5):
        self.period = 0.0 if rate_hz is None else 1.0 / positive(
            rate_hz, "rate_hz", "cycles per second; None runs as fast as possible")
        self.max_lag = positive(max_lag, "max_lag", "periods a late loop may catch up")
        self.next = time.monotonic()
        self.late = 0

    def wait(self) -> bool:
        self.next += self.period
        now = time.monotonic()
        delay = self.next - now
        if delay > 0:
            time.sleep(delay)
            return True
        if self.period:
            self.late += 1
        if -delay > self.max_lag * self.period:
            self.next = now
        return False


#: the sizes (m) of a part foamlab is made for: hands, fingers, grippers
MAX_SIZE, MIN_SIZE = 1.0, 1e-3


def _length_text(length: float) -> str:
    return f"{length:.3g} m" if length >= 1.0 else f"{length * 1e3:.3g} mm"


def check_extent(size: float, scale: float = 1.0, what: str = "the surface") -> None:
    """ValueError (suggesting a ``scale``) unless a part's largest extent, ``size`` m
    (after ``scale``), lies in MIN_SIZE..MAX_SIZE: outside it the coordinates are almost
    surely in other units, and every default (stiffnesses, tolerances, gravity) would be
    off by orders of magnitude.

    Example
    -------
    >>> check_extent(0.12)
    >>> check_extent(120.0)
    Traceback (most recent call last):
    ...
    ValueError: the surface is 120 m across: foamlab expects metres and parts 1 mm..1 m across; that looks like millimetres; pass scale=0.001 (or scale=0.01 for centimetres, 0.0254 for inches)
    """
    if MIN_SIZE <= size <= MAX_SIZE:
        return
    after = f" after scale={scale:g}" if scale != 1.0 else ""
    if size > MAX_SIZE:
        for factor, unit in ((1e-3, "millimetres"), (1e-6, "micrometres"), (1e-9, "nanometres")):
            if size * factor >= MIN_SIZE:
                break
        guess = f"that looks like {unit}; pass scale={scale * factor:g}"
        if factor == 1e-3:
            guess += f" (or scale={scale * 1e-2:g} for centimetres, {scale * 0.0254:g} for inches)"
    else:
        for factor in (1e3, 1e6, 1e9):
            if size * factor >= MIN_SIZE:
                break
        guess = (f"that looks like metres already; pass scale={scale * factor:g}"
                 if np.isclose(scale * factor, 1.0)
                 else f"pass scale={scale * factor:g} if that is what the coordinates need")
    raise ValueError(f"{what} is {_length_text(size)} across{after}: foamlab expects metres and "
                     f"parts {_length_text(MIN_SIZE)}..{_length_text(MAX_SIZE)} across; {guess}")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written, and every option's default in its help line."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "default" in text or not action.option_strings \
                or any(action.default is v for v in (None, False, True, argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)".lstrip()


class CommandParser(argparse.ArgumentParser):
    """The parser of every ``foamlab`` command: ``--help`` shows each option's default, and
    subcommands (``add_subparsers``) are parsers of this kind too.

    Example
    -------
    >>> p = CommandParser(prog="foamlab demo")
    >>> _ = p.add_argument("--seed", type=int, default=0, help="random seed")
    >>> "random seed (default: 0)" in p.format_help()
    True
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        # an option without a help line still shows its default
        if "help" not in kwargs and args and str(args[0]).startswith("-") \
                and not any(kwargs.get("default") is v for v in (None, False, True)) \
                and kwargs.get("action") not in ("help", "version"):
            kwargs["help"] = "(default: %(default)s)"
        return super().add_argument(*args, **kwargs)


_PIP_NAMES = {"sklearn": "scikit-learn", "serial": "pyserial", "dynamixel_sdk": "dynamixel-sdk",
              "stable_baselines3": "stable-baselines3"}


def require_extra(chapter: str, modules) -> None:
    """Refuse to load a chapter whose extra is not installed, saying which one to install
    (``pip install .`` gives the simulator alone; each chapter above it is an extra).

    Example
    -------
    >>> require_extra("view", ["numpy"])
    >>> require_extra("demo", ["numpy", "no_such_package_here"])
    Traceback (most recent call last):
    ...
    ModuleNotFoundError: foamlab.demo needs no_such_package_here, which is not installed: pip install \
'foamlab[demo]' (or the whole workbook: pip install -r environment.txt)
    """
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        names = ", ".join(_PIP_NAMES.get(m, m) for m in missing)
        raise ModuleNotFoundError(f"foamlab.{chapter} needs {names}, which {'is' if len(missing) == 1 else 'are'} "
                                  f"not installed: pip install 'foamlab[{chapter}]' (or the whole workbook: "
                                  f"pip install -r environment.txt)", name=missing[0])
