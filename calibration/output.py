"""The output folder of a calibration run: built beside its place and swapped in whole, so that it always holds the
result of one run, never a mix of two.

A run writes into a staging folder beside the output (``<name>.partial-XXXXXX``). At the end of a run that succeeded,
:meth:`OutputFolder.commit` puts it in the output's place with two renames (the old folder aside, the new one in,
the old one removed); a run that failed with a diagnosis to keep (its corners and a report marked failed) is moved by
:meth:`OutputFolder.keep_failed` to the output's place only where that held no calibration, else beside it
(``<name>.failed``); a run that failed with nothing to keep is removed by :meth:`OutputFolder.discard`.

What may be replaced (:func:`survey`): a new or empty folder, or one holding only a failed attempt of ``ocusim
calibrate``, always; one holding an earlier calibration, only with ``force``; anything else (a file the command does
not write, a folder it cannot tell is its own), never: ``force`` replaces the whole folder.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from calibration.errors import CalibrationError

__all__ = ["Contents", "OutputFolder", "survey"]

# What a run writes at the top of its folder: files, folders, and the plots' names.
OUTPUT_FILES = frozenset({"report.txt", "report.json", "corners.vnl", "rig.toml", "sweep.mcap"})
OUTPUT_FOLDERS = frozenset({"cameras", "images"})
PLOT_NAME = re.compile(r"(residuals|uncertainty)-\d+\.png")
STAMP = "ocusim calibrate"


@dataclass(frozen=True)
class Contents:
    """What a folder holds, as far as replacing it goes.

    Attributes:
        kind: ``absent``, ``empty``, ``failed`` (only a failed attempt of ``ocusim calibrate``), ``calibration``
            (only the outputs of an earlier run that succeeded), ``other`` (anything else).
        why: for ``other``, what makes it so (``holds notes.txt, which ...``).
    """

    kind: str
    why: str = ""


def _known(entry: Path) -> bool:
    """Whether ``entry`` (at the top of a folder) is something ``ocusim calibrate`` writes there."""
    name = entry.name
    if entry.is_symlink():
        return False
    if name in OUTPUT_FILES or PLOT_NAME.fullmatch(name):
        return entry.is_file()
    if name == "cameras":
        return entry.is_dir() and all(f.is_file() and f.suffix == ".cameramodel" for f in entry.iterdir())
    if name == "images":
        return entry.is_dir() and all(f.is_dir() and re.fullmatch(r"cam\d+", f.name) for f in entry.iterdir())
    return False


def _stamped_status(folder: Path) -> str | None:
    """``ok`` or ``failed`` as the folder's report.json (or, from an older run without one, its corners.vnl) says;
    None where neither was made by ``ocusim calibrate``."""
    report = folder / "report.json"
    if report.is_file():
        try:
            doc = json.loads(report.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return None
        if not isinstance(doc, dict) or not str(doc.get("command", "")).startswith(STAMP):
            return None
        return "failed" if doc.get("status") == "failed" else "ok"
    corners = folder / "corners.vnl"
    if corners.is_file():
        try:
            with open(corners, encoding="utf-8", errors="replace") as f:
                first = f.readline()
        except OSError:
            return None
        if first.startswith(f"## made by: {STAMP}"):
            # an older run wrote corners.vnl first and its report only on success
            return "ok" if (folder / "cameras").is_dir() else "failed"
    return None


def survey(folder: str | Path) -> Contents:
    """What ``folder`` holds (see :class:`Contents`); a path that is not a folder is ``other``."""
    folder = Path(folder)
    if not folder.exists() and not folder.is_symlink():
        return Contents("absent")
    if not folder.is_dir():
        return Contents("other", "exists and is not a folder")
    entries = sorted(folder.iterdir())
    if not entries:
        return Contents("empty")
    for e in entries:
        if not _known(e):
            return Contents("other", f"holds {e.name}, which ocusim calibrate does not write there")
    status = _stamped_status(folder)
    if status is None:
        return Contents("other", "holds no report.json or corners.vnl made by ocusim calibrate, so it is not known "
                                 "to be a calibration")
    return Contents("failed" if status == "failed" else "calibration")


class OutputFolder:
    """The output folder of one run, staged beside its place (see the module's docstring).

    Attributes:
        path: the output folder as named.
        stage: the staging folder the run writes into.
        replaces: what ``path`` held when the run started (a :class:`Contents` kind).
    """

    def __init__(self, path: str | Path, force: bool, inputs: list[tuple[str, str | Path]] = (),
                 option: str = "--out"):
        """Check that ``path`` may be replaced and that no input lies inside it, then create the staging folder.

        Args:
            path: the output folder.
            force: replace a folder that holds an earlier calibration.
            inputs: (what, path) of the files and folders the run reads (``--rig``, a SOURCE, ...): none may be inside
                a folder this run replaces.
            option: the option that named ``path``, for the messages.

        Raises:
            CalibrationError: ``path`` may not be replaced, or an input lies inside it, or the staging folder cannot
                be created beside it; one line naming ``option`` and the path.
        """
        self.path = Path(path)
        self.option = option
        where = f"{option} {self.path}"
        self._abs = Path(os.path.abspath(self.path))
        if Path.cwd().resolve().is_relative_to(self.path.resolve()):
            raise CalibrationError(f"{where}: is the current folder or holds it, and a run replaces its output folder "
                                   "as a whole: give a folder of its own (e.g. calibration)")
        contents = survey(self.path)
        if contents.kind == "other":
            raise CalibrationError(f"{where}: {contents.why}; give a new or empty folder (--force replaces only a "
                                   "folder of an earlier calibration, as a whole)")
        if contents.kind == "calibration" and not force:
            raise CalibrationError(f"{where}: the folder exists and is not empty (an earlier calibration); pass "
                                   "--force to replace it")
        if contents.kind in ("failed", "calibration"):
            here = self.path.resolve()
            for what, p in inputs:
                if Path(p).resolve().is_relative_to(here):
                    raise CalibrationError(f"{what} {p}: inside {where}, which this run replaces as a whole; copy it "
                                           "elsewhere first, or give another folder")
        self.replaces = contents.kind
        self._done = False
        try:
            self.stage = Path(tempfile.mkdtemp(dir=self._abs.parent, prefix=f"{self._abs.name}.partial-"))
            mask = os.umask(0)
            os.umask(mask)
            self.stage.chmod(0o777 & ~mask)  # mkdtemp's folder is private; the output is made as mkdir makes one
        except OSError as e:
            raise CalibrationError(f"{where}: cannot create the folder ({e.strerror or e})") from e

    def commit(self) -> Path:
        """Put the staging folder in the output's place; return the output's path.

        Raises:
            OSError: a rename failed (the old output is put back where it was).
        """
        _replace(self.stage, self._abs)
        self._done = True
        return self.path

    def failure_place(self) -> Path:
        """Where :meth:`keep_failed` puts a failed run: the output's place where that holds no calibration (nothing,
        or a failed attempt); else beside it, ``<name>.failed`` (where that holds nothing or a failed attempt); else
        the staging folder, where it is."""
        if self.replaces in ("absent", "empty", "failed") and survey(self._abs).kind in ("absent", "empty", "failed"):
            return self.path
        beside = self.path.parent / (self._abs.name + ".failed")
        return beside if survey(beside).kind in ("absent", "empty", "failed") else self.stage

    def keep_failed(self) -> Path:
        """Keep the staging folder of a failed run where it harms no calibration (:meth:`failure_place`); return
        where it is."""
        target = self.failure_place()
        self._done = True
        if target != self.stage:
            try:
                _replace(self.stage, target)
            except OSError:
                return self.stage
        return target

    def discard(self) -> None:
        """Remove the staging folder, unless it was committed or kept (a run that failed with nothing to keep, or
        was interrupted)."""
        if not self._done:
            shutil.rmtree(self.stage, ignore_errors=True)
            self._done = True


def _replace(new: Path, target: Path) -> None:
    """Put folder ``new`` in ``target``'s place, ``target`` (a folder, if it exists) removed."""
    target = Path(os.path.abspath(target))
    if not target.exists():
        os.rename(new, target)
        return
    if not any(target.iterdir()):
        target.rmdir()
        os.rename(new, target)
        return
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f"{target.name}.old-"))
    os.rename(target, old / "x")
    try:
        os.rename(new, target)
    except OSError:
        os.rename(old / "x", target)
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)
