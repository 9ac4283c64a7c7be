"""Who may do what: every command that reads or writes the records asks :func:`require` first, and every refusal is
logged in the records' audit.

The seed's three kinds of user (000_..., the Lille photocoagulation simulator): a system manager (``admin``) who
manages users and the database; ``expert``s who author exercises and evaluate their students; ``student``s who train
and follow their own progress.
"""

from __future__ import annotations

from training.errors import AccessDenied

__all__ = ["ACTIONS", "may", "require", "visible_users"]

ACTIONS: dict[str, tuple[str, ...]] = {
    "user.add": ("admin",),
    "user.list": ("admin", "expert"),  # an expert sees the names of their students only
    "user.passwd.other": ("admin",),
    "user.passwd.self": ("admin", "expert", "student"),
    "user.delete": ("admin",),
    "user.expert": ("admin",),  # give a student another expert (or none)
    "exercise.list": ("admin", "expert", "student"),
    "exercise.show": ("admin", "expert", "student"),
    "exercise.check": ("admin", "expert"),
    "exercise.add": ("expert", "admin"),
    "session.record": ("admin", "expert", "student"),
    "report.self": ("admin", "expert", "student"),
    "report.other": ("admin", "expert"),  # an expert: their own students only
    "rescore": ("admin", "expert"),  # an expert: their own students' sessions (and their own) only
}
"""Action -> the roles allowed to do it."""


def may(user, action: str, target=None) -> bool:
    """Whether ``user`` may do ``action`` (on ``target``, a user, where the action is about one)."""
    if user.role not in ACTIONS[action]:
        return False
    if action == "report.other" and user.role == "expert":
        return target is not None and target.expert_id == user.id
    return True


def visible_users(records, user) -> list | None:
    """The users whose sessions ``user`` may see and act on (``report``, ``rescore``): None for everyone's (an
    admin); an expert, their students and themself; a student, themself."""
    if user.role == "admin":
        return None
    if user.role == "expert":
        return [user, *records.students_of(user)]
    return [user]


def require(records, user, action: str, target=None, what: str = "") -> None:
    """Refuse ``action`` unless ``user``'s role allows it; refusals are logged in ``records``' audit.

    Raises:
        AccessDenied: ``user NAME (role): may not ACTION``, with who may.
    """
    if may(user, action, target):
        return
    detail = f"{what or action}" + (f" of {target.name}" if target is not None else "")
    records.audit(user.name, action, False, detail)
    if action == "report.other" and user.role == "expert":
        raise AccessDenied(f"user {user.name} (expert): {target.name} is not one of your students")
    if action == "report.other":
        raise AccessDenied(f"user {user.name} ({user.role}): may see only their own sessions, not {target.name}'s")
    raise AccessDenied(f"user {user.name} ({user.role}): may not {what or action} (allowed: "
                       f"{', '.join(ACTIONS[action])})")
