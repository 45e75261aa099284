"""A software prefetch for kernels: ``prefetch(a, i)`` asks the CPU to bring element i of a into
its caches ahead of use (LLVM's ``llvm.prefetch``: read, high locality, data). It is a hint: it
changes no value, and an address it names need not be valid (x86 and ARM drop such hints).

Kernels whose loops read records at indices they find through other arrays (a gather the
hardware prefetcher cannot predict) name the record a few iterations ahead, so its memory
latency overlaps the work of the iterations in between.
"""

from __future__ import annotations

from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic


@intrinsic
def prefetch(typingctx, arr, idx):
    """``prefetch(a, i)`` in a kernel: a C-contiguous array a, i its flat element index."""
    if not isinstance(arr, types.Array) or arr.layout != "C" or not isinstance(idx, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, value=args[0])
        ptr = builder.gep(ary.data, [args[1]])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch")
        # read (0), high temporal locality (3), the data cache (1)
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen
