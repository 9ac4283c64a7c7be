"""``ocusim exercise show``: a category scaled by another says so (the photocoagulation exercises' efficiency earns
its points only as far as the treatment it asks for is done)."""

from __future__ import annotations

from training.curriculum import find_exercise


def test_a_scaled_category_says_by_what(user_env, cli):
    assert cli("user", "add", "root", "--role", "admin", "--password-stdin", stdin="rootpass1\n")[0] == 0
    assert cli("login", "root", "--password-stdin", stdin="rootpass1\n")[0] == 0
    ex = find_exercise("slit_lamp_barrage")
    scaled = [c for c in ex.categories if c.scaled_by]
    assert scaled  # the barrage's efficiency is scaled by its target achievement
    code, out, err = cli("exercise", "show", "slit_lamp_barrage")
    assert code == 0, err
    for c in ex.categories:
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(f"{c.name}:"))
        assert (f"times the share earned of {c.scaled_by}" in line) == bool(c.scaled_by), line
