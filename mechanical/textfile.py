"""Reading a text file a user named (a rig, a link description, a configuration): what the operating system refuses,
said in one line naming the file, as the caller's own error."""

from __future__ import annotations

from pathlib import Path

__all__ = ["read_text_file"]


def read_text_file(path: str | Path, error: type[Exception], what: str) -> str:
    """The UTF-8 text of ``path``, a ``what`` (a TOML file, named as a user knows it: ``"rig file"``).

    Raises:
        error: (the caller's class, given the message) ``"{path}: ..."``: no such file (or a path through a file),
            a folder, not UTF-8 text (the reason and the byte), or not readable (the system's reason); ``what`` takes
            "an" before a vowel.
    """
    path = Path(path)
    a = "an" if what[:1].lower() in "aeiou" else "a"  # "an exercise file", "a rig file"
    try:
        return path.read_text(encoding="utf-8")
    except (FileNotFoundError, NotADirectoryError) as e:
        raise error(f"{path}: no such {what}") from e
    except IsADirectoryError as e:
        raise error(f"{path}: a folder, not {a} {what} (TOML)") from e
    except UnicodeDecodeError as e:
        raise error(f"{path}: not a text file ({a} {what} is TOML): {e.reason} at byte {e.start}") from e
    except OSError as e:
        raise error(f"{path}: cannot be read: {e.strerror or e}") from e
