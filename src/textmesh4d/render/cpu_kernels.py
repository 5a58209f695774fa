"""The compiled CPU kernels under their former module name: :mod:`textmesh4d.render.cpu`
(one module per pass) re-exported, with the private kernels the tests call directly."""

from __future__ import annotations

from .cpu import *  # noqa: F403
from .cpu import __all__ as _public
from .cpu.antialias import _face_orientation, _mark_row_span, _pair_mask, _view_pairs
from .cpu.common import _prefetch
from .cpu.forward import _render_forward

__all__ = [
    *_public,
    "_face_orientation",
    "_mark_row_span",
    "_pair_mask",
    "_prefetch",
    "_render_forward",
    "_view_pairs",
]
