"""Constants and scalar helpers shared by the kernels of the compiled CPU path.

Reads and writes nothing: the band height, the vector widths of the z-buffer and of the
shading, the depth ring's rows, the face set-up's chunk, the states of a set-up face and the
backward's prefetch distances, all compile-time constants of the kernels that import them;
``_ceil``/``_floor`` (int results without a libm call), and two LLVM intrinsics:
``_prefetch`` (a read prefetch hint, no effect on values) and ``_max_no_nan`` (one max
instruction for floats known not to be NaN, the z-buffer's write rule in docs/rendering.md,
"Rules the kernels follow").
"""

from __future__ import annotations

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

ROWS_PER_BAND = 8
"""Image rows per rasterization task (a task owns its rows: tasks are independent)."""

LANES = 16
"""Columns the z-buffer tests at once, branch-free (two AVX2 or one AVX-512 vector of float32);
its row work arrays have this many columns beyond the image."""

SHADE_LANES = 8
"""Pixels of a run the shading computes at once, branch-free (runs are a few pixels long:
wider chunks waste more lanes than they save)."""

DEPTH_RING_ROWS = 2 * ROWS_PER_BAND
"""Rows of the render's depth ring (image row r at row r & DEPTH_RING_MASK): the pairs of a
band are found once the band below is shaded, so two bands' depths are read at once."""
DEPTH_RING_MASK = DEPTH_RING_ROWS - 1
assert DEPTH_RING_ROWS & DEPTH_RING_MASK == 0, "the ring's rows are indexed by a bit mask"


@njit(cache=True, inline="always")
def _ceil(x):
    """⌈x⌉ as an int for finite |x| < 2⁶³ (numba's math.ceil is a libm call)."""
    i = int(x)
    return i + 1 if x > i else i


@njit(cache=True, inline="always")
def _floor(x):
    """⌊x⌋ as an int for finite |x| < 2⁶³."""
    i = int(x)
    return i - 1 if x < i else i


@intrinsic
def _prefetch(typingctx, arr, row):
    """Hint the CPU to bring row `row` of the C-contiguous array arr into its caches (LLVM's
    prefetch: read, high locality); no effect on values. For gathers whose addresses are known
    a few steps ahead, which the hardware prefetcher does not follow."""
    if not isinstance(arr, types.Array) or not isinstance(row, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        arr_type = signature.args[0]
        array = context.make_array(arr_type)(context, builder, args[0])
        index = context.cast(builder, args[1], signature.args[1], types.intp)
        zero = context.get_constant(types.intp, 0)
        ptr = cgutils.get_item_pointer2(
            context, builder, array.data, cgutils.unpack_tuple(builder, array.shape),
            cgutils.unpack_tuple(builder, array.strides), arr_type.layout,
            [index] + [zero] * (arr_type.ndim - 1), wraparound=False, boundscheck=False,
        )  # fmt: skip
        byte_ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn_type = ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fn_type, "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, byte_ptr), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, row), codegen


@intrinsic
def _max_no_nan(typingctx, a, b):
    """max(a, b) of two floats of one type that are not NaN (LLVM's maxnum with the no-NaN
    flag: one max instruction, where a select of a loaded value may become a masked store
    and NumPy's fmax adds its NaN tests)."""
    if not isinstance(a, types.Float) or a != b:
        return None

    def codegen(context, builder, signature, args):
        ty = context.get_value_type(signature.args[0])
        fn_type = ir.FunctionType(ty, [ty, ty])
        name = "llvm.maxnum.f32" if signature.args[0] == types.float32 else "llvm.maxnum.f64"
        fn = cgutils.get_or_insert_function(builder.module, fn_type, name)
        return builder.call(fn, list(args), fastmath=("nnan",))

    return a(a, b), codegen


FRONT, BACK = 1, 2
"""States of a set-up face besides 0 (draws nothing): seen from the front (or across the eye
plane), or from behind in front of the eye."""

TILE = 16
"""Columns per tile of the z-buffer's occlusion bound for faces seen from behind."""

SETUP_CHUNK = 256
"""Faces the set-up gathers and then sets up at once (:func:`_setup_faces`)."""
SETUP_ROWS = 27
"""Values per face in the set-up's work array: 9 corner coordinates, 13 coef, 4 box, valid."""

PAIRS_AHEAD = 4
"""Silhouette pairs ahead whose image gradient the render's backward prefetches."""

RUNS_AHEAD = 16
"""Entries (runs, silhouette corrections) ahead, in face order, whose image gradient the
render's backward prefetches: a face's runs are a few pixels each, so fewer entries ahead
than this are not enough time for the gradient's rows to arrive from the last-level cache
(at 10k faces 512², 4 entries ahead left the backward about 0.15 ms per frame slower)."""
