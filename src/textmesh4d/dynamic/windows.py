"""Windows: which frames of an L-frame animation one step deforms, renders and scores.

Each step of the dynamic stage works on a window of W consecutive frames
``start, start+1, …, start+W−1`` (``dynamic.window``). Without a loop a window lies inside
the clip (``start ≤ L−W``); with ``dynamic.loop`` the indices are taken mod L, so a window
may run over the wrap L−1 → 0 and the guidance sees that pair like any other.

The temporal smoothness of a window runs over its **chain**: the window's frames plus the
frame before and the frame after it (mod L with a loop; none past the clip's ends
without), so the window stays tied to the frames around it; those neighbours enter as
constants. A chain has at most as many pairs as the clip (L−1, or L with a loop): a loop
window of all L frames has the chain ``start, …, start+L−1, start``.

:class:`WindowSampler` draws the starts (``dynamic.window_starts``):

- ``random``: epochs, each a random permutation of the N valid starts (N = L−W+1, or L
  with a loop). Every start, hence every frame and every consecutive pair (the wrap pair
  L−1 → 0 included with a loop), is drawn within the N steps of each epoch, so within
  2N−1 steps counted from any step.
- ``stride``: starts advance by s = max(W−1, 1), consecutive windows sharing one frame.
  With a loop the starts are k·s mod L: any ⌈L/s⌉ consecutive windows cover every frame
  and every pair. Without one a pass is 0, s, 2s, … and last L−W (n = ⌈(L−W)/s⌉ + 1
  windows), repeated: every frame and pair within n steps of a pass's start, 2n−1 from
  any step.

The sampler has its own seeded generator (the stage's camera and sample draws are not
shifted by it) and a state (:meth:`WindowSampler.state_dict`) the checkpoints keep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from textmesh4d.errors import ConfigError

WindowStarts = Literal["random", "stride"]
"""How :class:`WindowSampler` picks window starts."""

MIN_LOOP_FRAMES = 3
"""A loop needs at least this many frames (with two, the wrap pair is the other pair)."""


def resolve_window(window: int | None, num_frames: int, native_frames: int | None) -> int:
    """W from ``dynamic.window``: None → the guidance's native frame count, or L if smaller
    (L when it has none); 0 → L. ConfigError when W > L."""
    if window is None:
        return num_frames if native_frames is None else min(native_frames, num_frames)
    if window == 0:
        return num_frames
    check_window(window, num_frames, False)
    return window


def check_window(window: int | None, num_frames: int, loop: bool) -> None:
    """One-line ConfigError for a window longer than the clip or a loop too short."""
    if loop and num_frames < MIN_LOOP_FRAMES:
        raise ConfigError(
            f"a loop needs at least {MIN_LOOP_FRAMES} frames, got num_frames={num_frames}"
        )
    if window is not None and window > num_frames:
        if loop:
            raise ConfigError(
                f"window={window} is longer than the loop of num_frames={num_frames}: a window "
                "would wrap into itself; give at least as many frames as the window"
            )
        raise ConfigError(f"window={window} is longer than the clip (num_frames={num_frames})")


@dataclass
class Window:
    """The frames of one step (module docstring)."""

    frames: Tensor
    """(W,) long frame indices, in playing order (mod L with a loop)."""
    chain: Tensor
    """(C,) long frames of the smoothness chain: the window with its neighbours."""
    in_window: Tensor
    """(C,) bool: which chain entries are window frames (the others are constants)."""
    position: Tensor
    """(C,) long: each chain entry's index into :attr:`frames` (−1 outside the window)."""
    num_frames: int
    """L."""
    pairs_total: int
    """Pairs of the whole clip (L−1, or L with a loop): the smoothness averages over it."""

    @property
    def size(self) -> int:
        return int(self.frames.shape[0])

    @property
    def is_everything(self) -> bool:
        """True for the window 0..L−1 whose chain is itself (the unwindowed stage)."""
        return (
            self.size == self.num_frames
            and torch.equal(self.chain, self.frames)
            and bool((self.frames == torch.arange(self.num_frames)).all())
        )


def make_window(start: int, size: int, num_frames: int, loop: bool) -> Window:
    """The window of ``size`` frames from ``start`` in a clip of ``num_frames`` (module docstring)."""
    length = num_frames
    if not loop and start + size > length:
        raise ConfigError(f"window {start}..{start + size - 1} runs past the clip of {length}")
    frames = [(start + k) % length for k in range(size)]
    before = (start - 1) % length if (loop or start > 0) else None
    after = (start + size) % length if (loop or start + size < length) else None
    chain = (
        ([before] if before is not None else []) + frames + ([after] if after is not None else [])
    )
    max_pairs = length if loop else length - 1
    if len(chain) - 1 > max_pairs and before is not None:
        chain = chain[1:]
    where = {f: i for i, f in enumerate(frames)}
    position = [where.get(f, -1) for f in chain]
    return Window(
        frames=torch.tensor(frames, dtype=torch.long),
        chain=torch.tensor(chain, dtype=torch.long),
        in_window=torch.tensor([p >= 0 for p in position]),
        position=torch.tensor(position, dtype=torch.long),
        num_frames=length,
        pairs_total=max(max_pairs, 1),
    )


class WindowSampler:
    """Draws the window of every step (module docstring).

    Args:
        num_frames: L.
        size: W (1 ≤ W ≤ L).
        loop: windows wrap mod L.
        starts: ``random`` or ``stride``.
        seed: seed of the sampler's own generator (``random``).
    """

    def __init__(
        self, num_frames: int, size: int, loop: bool, starts: WindowStarts, seed: int = 0
    ) -> None:
        check_window(size, num_frames, loop)
        if size < 1:
            raise ConfigError(f"window must be at least 1 frame, got {size}")
        self.num_frames, self.size, self.loop, self.kind = num_frames, size, loop, starts
        self.generator = torch.Generator().manual_seed(seed)
        self.count = 0
        """Windows drawn so far."""
        self.order: list[int] = []
        """``random``: the current epoch's starts still to come."""

    @property
    def num_starts(self) -> int:
        """N, the valid starts: L with a loop, else L−W+1."""
        return self.num_frames if self.loop else self.num_frames - self.size + 1

    @property
    def stride(self) -> int:
        return max(self.size - 1, 1)

    def coverage_bound(self) -> int:
        """Steps from any step within which every frame and pair is drawn (module docstring)."""
        if self.kind == "random":
            return 2 * self.num_starts - 1
        if self.loop:
            return math.ceil(self.num_frames / self.stride)
        return 2 * len(self._pass()) - 1

    def _pass(self) -> list[int]:
        last = self.num_frames - self.size
        return list(range(0, last, self.stride)) + [last]

    def next_start(self) -> int:
        """The start of the next window (advances the sampler)."""
        if self.kind == "random":
            if not self.order:
                perm = torch.randperm(self.num_starts, generator=self.generator)
                self.order = perm.tolist()
            start = self.order.pop(0)
        elif self.loop:
            start = (self.count * self.stride) % self.num_frames
        else:
            starts = self._pass()
            start = starts[self.count % len(starts)]
        self.count += 1
        return start

    def next(self) -> Window:
        """The next step's window."""
        return make_window(self.next_start(), self.size, self.num_frames, self.loop)

    def state_dict(self) -> dict:
        """Where the sequence of windows stands (resume continues it)."""
        return {
            "count": self.count,
            "order": torch.tensor(self.order, dtype=torch.long),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.count = int(state["count"])
        self.order = [int(x) for x in state["order"].tolist()]
        self.generator.set_state(state["generator"])
