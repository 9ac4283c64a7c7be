"""``ocusim gallery``: a real run of the command (a subprocess) at a small size: the page names every view's PNG,
each a stereo pair of the size asked for, no two alike but the unstained ILM's and the bare view's (the ILM is
clear), the slit lamp's among them; bad options and an occupied folder are refused in one line."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np

from render.sinks import read_png


def _gallery(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ocusim.cli", "gallery", *args], capture_output=True, text=True,
                          timeout=300)


def test_gallery_writes_every_view_into_one_page(tmp_path):
    out = tmp_path / "g"
    p = _gallery("--out", str(out), "--size", "96x64", "--texture-px", "512")
    assert p.returncode == 0, p.stderr
    page = (out / "index.html").read_text()
    names = re.findall(r'<img src="([^"]+)"', page)
    assert len(names) >= 12 and len(set(names)) == len(names)
    for key in ("pupil", "wide", "macular", "erm_before_peel", "erm_after_peel", "ilm_bbg", "damage",
                "vitreous_stained", "dof_on_retina", "slitlamp_central", "slitlamp_mirror", "slitlamp_mirror_13deg"):
        assert any(key in n for n in names), key
    assert "ocusim gallery --out" in page  # stamped with the command that made it
    images = [read_png(out / n) for n in names]
    assert all(im.shape == (64, 192, 3) for im in images)
    stem = [re.sub(r"^\d+_|\.png$", "", n) for n in names]
    same = {("macular", "ilm_unstained")}  # the unstained ILM is clear: the same view as without it
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            d = np.abs(images[i].astype(int) - images[j]).mean()
            if (stem[i], stem[j]) in same:
                assert d == 0.0, (names[i], names[j])
            else:
                assert d > 0.3, (names[i], names[j])
    # The slit lamp through the mirror: lit in both eyes, and with the variator the eyes' lit parts overlap far more
    # than without it (at the focal plane, which both eyes' views share, image for image)
    def lit(n):
        pair = images[names.index(n)].max(axis=2) > 20
        return pair[:, :96], pair[:, 96:]

    [reduced] = [n for n in names if n.endswith("_slitlamp_mirror.png")]
    [full] = [n for n in names if n.endswith("_slitlamp_mirror_13deg.png")]

    def overlap(n):
        left, right = lit(n)
        return (left & right).sum() / max(1, (left | right).sum())

    assert all(e.sum() > 20 for e in lit(reduced)), reduced
    assert overlap(reduced) > 0.6 and overlap(reduced) > 2 * overlap(full), (overlap(reduced), overlap(full))
    # Again into the same folder: refused without --force, nothing lost.
    p = _gallery("--out", str(out), "--size", "96x64")
    assert p.returncode == 1 and "--force" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert (out / "index.html").read_text() == page
    p = _gallery("--out", str(tmp_path / "h"), "--size", "96by64")
    assert p.returncode == 2 and "--size '96by64'" in p.stderr
    p = _gallery("--out", str(tmp_path / "h"), "--size", "8x8")
    assert p.returncode == 2 and "[16, 4096]" in p.stderr
