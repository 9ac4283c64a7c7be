"""Old path, kept for ``ocusim`` until it imports :mod:`biomech.membrane`: re-exports only (to be removed)."""

from biomech.membrane.tissue import MembraneParams, build_membrane, node_areas, spacing_for_nodes

__all__ = ["MembraneParams", "build_membrane", "node_areas", "spacing_for_nodes"]
