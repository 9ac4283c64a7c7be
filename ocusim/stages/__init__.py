"""The stages of a run, one a file; each has ``name``, ``open(sim)``, ``run(tick, sim)`` and ``close()``
(``ocusim.loop.Stage``)."""

__all__ = ["cameras", "instruments", "membrane", "recorded", "recorder", "render", "tracking", "truth_score", "twin"]
