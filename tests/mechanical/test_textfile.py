"""A user-named text file that cannot be read: one line naming the file and why, as the caller's error class; every
loader of a user's TOML file says it so."""

from __future__ import annotations

import pytest

from mechanical.errors import MechanicalError
from mechanical.link.sensors import LinkDescriptionError, load_link_description
from mechanical.rig import RigError, load_rig
from mechanical.textfile import read_text_file
from ocusim.config import load_config
from ocusim.errors import ConfigError


class _Refused(MechanicalError):
    pass


def _cases(tmp_path):
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "folder").mkdir()
    (tmp_path / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    (tmp_path / "plain").write_text("x")
    return [(tmp_path / "absent.toml", "no such {what}"),
            (tmp_path / "plain" / "under_a_file.toml", "no such {what}"),
            (tmp_path / "folder", "a folder, not {a} {what} (TOML)"),
            (tmp_path / "latin1.toml", "not a text file ({a} {what} is TOML): invalid continuation byte at byte 11"),
            # the kernel refuses to read it: EIO
            ("/proc/self/mem", "cannot be read: Input/output error")]


def test_each_refusal_is_one_line_naming_the_file_and_why(tmp_path):
    for path, why in _cases(tmp_path):
        with pytest.raises(_Refused) as err:
            read_text_file(path, _Refused, "probe file")
        assert str(err.value) == f"{path}: {why.format(a='a', what='probe file')}"
        assert err.value.__cause__ is not None  # the system's own error kept as the cause


def test_a_readable_file_is_its_text(tmp_path):
    (tmp_path / "ok.toml").write_text('name = "café"\n', encoding="utf-8")
    assert read_text_file(tmp_path / "ok.toml", _Refused, "probe file") == 'name = "café"\n'


def _loaders():
    from calibration.boards import BoardError, load_board
    from ocusim.laser_exercise import load_exercise as load_laser_exercise
    from training.curriculum import load_exercise
    from training.errors import CurriculumError

    return [(load_rig, RigError, "rig file"), (load_link_description, LinkDescriptionError, "link description"),
            (load_config, ConfigError, "configuration file"), (load_board, BoardError, "board file"),
            (lambda p: load_laser_exercise(p, 12.0, (0.0, 0.0, 0.0)), ConfigError, "laser exercise"),
            (load_exercise, CurriculumError, "exercise file")]


def test_the_loaders_refuse_as_the_reader_does(tmp_path):
    """Every loader of a user's TOML file: the rig, the link description, the configuration, a calibration board,
    a laser exercise, a curriculum exercise."""
    for load, error, what in _loaders():
        for path, why in _cases(tmp_path / what.replace(" ", "_")):
            with pytest.raises(error) as err:
                load(path)
            article = "an" if what == "exercise file" else "a"  # "an exercise file" (it said "a exercise file")
            assert str(err.value) == f"{path}: {why.format(a=article, what=what)}", what


def test_a_file_named_with_a_vowel_takes_an(tmp_path):
    (tmp_path / "folder").mkdir()
    with pytest.raises(_Refused) as err:
        read_text_file(tmp_path / "folder", _Refused, "exercise file")
    assert str(err.value) == f"{tmp_path / 'folder'}: a folder, not an exercise file (TOML)"
