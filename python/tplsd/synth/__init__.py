"""Synthetic man-made scenes with exact, occlusion-aware line ground truth.

tplsd has no real training data, so it renders its own: perspective Manhattan rooms and corridors
with doors, windows, frames, tiles, shelves and furniture; building facades; and SOLD2-style simple
shapes (polygons, stars, cubes, checkerboards, stripes). Surfaces are textured and shaded, objects
cast soft shadows, and the image gets blur, sensor noise, colour shifts and JPEG artefacts.
Distractors (curves, circles, blobs, text-like marks, fine texture) have no line ground truth.

How the ground truth is made. Every surface is a polygon in painter's order; an ID map at twice
the resolution records which surface shows at each point. A polygon edge is ground truth where the
surfaces just either side of it differ, one of them is the edge's own surface, neither is a
distractor, and their colours differ enough to see (``min_contrast``). So only the visible parts of
edges count. Visible runs end exactly where the edge meets another edge (occlusion T-junctions),
and edges shared by two surfaces count once. Collinear pieces that meet end to end are joined,
and a segment is not split where another segment ends on it. That is how the Wireframe
annotations draw lines: in the labels of its 462 test images, a segment's end lies on another
segment's interior 12,495 times, and only 101 times do two collinear pieces meet at a third
segment's end.

The ground truth follows tplsd's coordinate convention (:mod:`tplsd.lines`): pixel ``(c, r)`` is
centred on ``(c + 0.5, r + 0.5)`` and the image spans ``[0, W] x [0, H]``.

>>> from tplsd.synth import render
>>> s = render(7, size=160)
>>> s.image.shape, s.image.dtype, s.lines.shape[1]
((160, 160, 3), dtype('uint8'), 4)
>>> bool((render(7, size=160).image == s.image).all())  # deterministic per seed
True
"""

from .dataset import write_dataset
from .scene import KIND_WEIGHTS, KINDS, Scene, render

__all__ = ["KINDS", "KIND_WEIGHTS", "Scene", "render", "write_dataset"]
