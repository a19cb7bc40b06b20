"""The clock, the sleep and the compiler barrier for compiled (numba) real-time code.

Import only where numba is installed (the ``fast`` extra): :mod:`ttlqg.realtime.compiled`
imports it lazily and says why when it cannot.

Each is an intrinsic that calls the C library by symbol name (``clock_gettime``,
``clock_nanosleep``), so a function using them is cached on disk like any other (a ctypes
pointer would be a run-time constant, which numba will not cache), and no Python object is
made per call. The clock is ``CLOCK_MONOTONIC``, the clock of ``time.monotonic_ns()`` on
Linux: the one the shared-memory layout's timestamps are on
(:mod:`ttlqg.optics.shared_layout`).

:func:`compiler_barrier` keeps the compiler from moving loads and stores across it: a
seqlock's reads (sequence, data, sequence again) and writes (odd, data, even) must stay in
program order. On x86 the processor keeps them so (total store order; loads are not
reordered with loads), as it does for the Python reference whose numpy writes are calls.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["monotonic_ns", "sleep_until_ns", "compiler_barrier", "generator_at", "generator_addresses",
           "CLOCK_MONOTONIC"]  # fmt: skip

CLOCK_MONOTONIC = 1
"""Linux's ``CLOCK_MONOTONIC`` (``time.monotonic_ns``)."""
_TIMER_ABSTIME = 1
_BILLION = 1_000_000_000

_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_TIMESPEC = ir.LiteralStructType([_I64, _I64])  # struct timespec on 64-bit Linux


def _field(builder: ir.IRBuilder, slot: ir.Value, index: int) -> ir.Value:
    return builder.gep(slot, [ir.Constant(_I32, 0), ir.Constant(_I32, index)])


@intrinsic
def monotonic_ns(typingctx):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """``time.monotonic_ns()`` in compiled code: ``clock_gettime(CLOCK_MONOTONIC)`` (ns, int64)."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        function = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_I32, [_I32, _TIMESPEC.as_pointer()]), "clock_gettime"
        )
        slot = cgutils.alloca_once(builder, _TIMESPEC)
        builder.call(function, [ir.Constant(_I32, CLOCK_MONOTONIC), slot])
        seconds, nanoseconds = builder.load(_field(builder, slot, 0)), builder.load(_field(builder, slot, 1))
        return builder.add(builder.mul(seconds, ir.Constant(_I64, _BILLION)), nanoseconds)

    return types.int64(), codegen


@intrinsic
def sleep_until_ns(typingctx, deadline):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Sleep until ``deadline`` (ns on the monotonic clock); return ``clock_nanosleep``'s error (0, or EINTR).

    An absolute deadline: a sleep cut short by a signal, or entered late, does not drift.
    """

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        function = cgutils.get_or_insert_function(
            builder.module,
            ir.FunctionType(_I32, [_I32, _I32, _TIMESPEC.as_pointer(), _TIMESPEC.as_pointer()]),
            "clock_nanosleep",
        )
        slot = cgutils.alloca_once(builder, _TIMESPEC)
        (value,) = args
        billion = ir.Constant(_I64, _BILLION)
        builder.store(builder.sdiv(value, billion), _field(builder, slot, 0))
        builder.store(builder.srem(value, billion), _field(builder, slot, 1))
        null = ir.Constant(_TIMESPEC.as_pointer(), None)
        return builder.call(
            function, [ir.Constant(_I32, CLOCK_MONOTONIC), ir.Constant(_I32, _TIMER_ABSTIME), slot, null]
        )

    if not isinstance(deadline, types.Integer):
        return None
    return types.int32(types.int64), codegen


@intrinsic
def compiler_barrier(typingctx):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """No instruction: memory accesses are not moved across it (module docstring)."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        fence = ir.InlineAsm(ir.FunctionType(ir.VoidType(), []), "", "~{memory}", side_effect=True)
        builder.call(fence, [])
        return context.get_dummy_value()

    return types.none(), codegen


@intrinsic
def generator_at(typingctx, state, next_uint64, next_uint32, next_double, bit_generator):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """A numpy ``Generator`` in compiled code from its bit generator's addresses (``bit_generator.ctypes``).

    numba unboxes a ``Generator`` argument at every call through its Python attributes
    and ctypes (5.4 us a call measured, a fifth of a compiled bench frame); the addresses
    do not change while the generator lives, so a caller reads them once
    (:func:`generator_addresses`) and passes five integers. The value is numba's own
    ``Generator`` (its methods draw through the bit generator's functions, advancing the
    Python generator's state as numpy's own draws do) without the Python object: it must not
    be returned to Python, and the caller keeps the generator alive.
    """
    generator_type = types.NumPyRandomGeneratorType("NumPyRandomGeneratorType")
    bit_generator_type = types.NumPyRandomBitGeneratorType("bit_generator")

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        state_value, uint64, uint32, double, bitgen = args
        bits = cgutils.create_struct_proxy(bit_generator_type)(context, builder)
        bits.parent = cgutils.get_null_value(bits.parent.type)
        bits.state_address = state_value
        bits.state = state_value
        bits.fnptr_next_uint64 = uint64
        bits.fnptr_next_uint32 = uint32
        bits.fnptr_next_double = double
        bits.bit_generator = bitgen
        generator = cgutils.create_struct_proxy(generator_type)(context, builder)
        generator.bit_generator = bits._getvalue()
        generator.meminfo = cgutils.get_null_value(generator.meminfo.type)  # no Python object to keep alive
        generator.parent = cgutils.get_null_value(generator.parent.type)
        return generator._getvalue()

    arguments = (state, next_uint64, next_uint32, next_double, bit_generator)
    if not all(isinstance(argument, types.Integer) for argument in arguments):
        return None
    return generator_type(types.uintp, types.uintp, types.uintp, types.uintp, types.uintp), codegen


def generator_addresses(generator: object) -> tuple[int, int, int, int, int]:
    """The five addresses :func:`generator_at` takes, read from ``generator.bit_generator.ctypes``."""
    import ctypes

    bits = generator.bit_generator.ctypes  # type: ignore[attr-defined]

    def address(pointer: object) -> int:
        return int(ctypes.cast(pointer, ctypes.c_void_p).value or 0)

    return (int(bits.state_address), address(bits.next_uint64), address(bits.next_uint32),
            address(bits.next_double), address(bits.bit_generator))  # fmt: skip
