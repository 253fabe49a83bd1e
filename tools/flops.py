"""FLOPs of a piece of torch work, and the bare matrix products it runs, for `onevla bench`.

`count(fn)` runs `fn()` once under `torch.utils.flop_counter.FlopCounterMode` (display off) and under
`MatmulLog`, a dispatch mode that records the shape of every matrix product the work dispatched, and
returns both (`FlopReport`). FlopCounterMode counts a matrix product (mm, addmm, bmm, baddbmm) of an (m, k)
by (k, n) operand pair as 2 m k n, a convolution as 2 x its multiply-adds, and attention as its two
batched products forward and five backward; it counts nothing else (norms, activations, the optimiser).
On a CPU, `F.scaled_dot_product_attention` runs `aten._scaled_dot_product_flash_attention_for_cpu` (and its
backward), which FlopCounterMode (torch 2.14) does not know: `CPU_ATTENTION` counts them with its own
formulas for the GPU kernels, and `MatmulLog` records the batched products those formulas count.

`MatmulReplay(matmuls)` runs exactly the recorded products again, back to back, on random float32
operands of the same shapes and memory layout (an operand the work read transposed is laid out
transposed): the FLOP/s of bare matrix products of the work's own shapes, the denominator of a
model-FLOP utilisation that any machine can reach (`onevla bench`'s `train_mfu`).
"""

import time
from dataclasses import dataclass, field

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

aten = torch.ops.aten
MM_OPS = {aten.mm.default: "mm", aten.addmm.default: "addmm", aten.bmm.default: "bmm",
          aten.baddbmm.default: "baddbmm"}  # fmt: skip
SDPA_CPU = aten._scaled_dot_product_flash_attention_for_cpu.default
SDPA_CPU_BACKWARD = aten._scaled_dot_product_flash_attention_for_cpu_backward.default
# FlopCounterMode's operation names whose FLOPs are matrix products (the rest: convolutions)
MATMUL_NAMES = ("mm", "addmm", "bmm", "baddbmm", "_scaled_dot_product_flash_attention_for_cpu",
                "_scaled_dot_product_flash_attention_for_cpu_backward")  # fmt: skip


def _cpu_attention(query, key, value, *args, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_attention_backward(grad_out, query, key, value, *args, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


# FlopCounterMode looks its formulas up by operation packet (all overloads)
CPU_ATTENTION = {
    SDPA_CPU.overloadpacket: _cpu_attention,
    SDPA_CPU_BACKWARD.overloadpacket: _cpu_attention_backward,
}


@dataclass(frozen=True)
class Matmul:
    """One (batch of) matrix product(s): (batch, m, k) @ (batch, k, n), 2 batch m k n FLOPs. `a_t` / `b_t`:
    the operand was stored transposed (column-major); `bias`: an addmm / baddbmm (the add is not counted)."""

    batch: int
    m: int
    k: int
    n: int
    a_t: bool = False
    b_t: bool = False
    bias: bool = False

    @property
    def flops(self) -> int:
        return 2 * self.batch * self.m * self.k * self.n


def _transposed(t: torch.Tensor) -> bool:
    """Whether a 2-D (or batched) operand is laid out as the transpose of a contiguous one."""
    return t.dim() >= 2 and t.stride(-2) == 1 and t.stride(-1) != 1 and t.shape[-1] > 1


def _attention(q_shape, k_shape, v_shape) -> list[Matmul]:
    """The forward's products as FlopCounterMode counts them: scores = q k^T, out = p v."""
    b, h, s_q, d = q_shape
    s_k, d_v = k_shape[2], v_shape[3]
    return [Matmul(b * h, s_q, d, s_k, b_t=True), Matmul(b * h, s_q, s_k, d_v)]


def _attention_backward(q_shape, k_shape, v_shape) -> list[Matmul]:
    """The backward's five products, as `sdpa_backward_flop_count`: the scores again, dP = dO v^T,
    dV = p^T dO, dQ = dS k, dK^T = q^T dS."""
    b, h, s_q, d = q_shape
    s_k, d_v = k_shape[2], v_shape[3]
    bh = b * h
    return [Matmul(bh, s_q, d, s_k, b_t=True), Matmul(bh, s_q, d_v, s_k, b_t=True),
            Matmul(bh, s_k, s_q, d_v, a_t=True), Matmul(bh, s_q, s_k, d),
            Matmul(bh, d, s_q, s_k, a_t=True)]  # fmt: skip


class MatmulLog(TorchDispatchMode):
    """Records a `Matmul` for every matrix product dispatched while active (and the products of CPU
    attention, forward and backward), in the order they ran."""

    def __init__(self):
        super().__init__()
        self.matmuls: list[Matmul] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = MM_OPS.get(func)
        if name is not None:
            a, b = (args[1], args[2]) if name in ("addmm", "baddbmm") else (args[0], args[1])
            batch = a.shape[0] if a.dim() == 3 else 1
            self.matmuls.append(Matmul(batch, a.shape[-2], a.shape[-1], b.shape[-1], _transposed(a),
                                       _transposed(b), name in ("addmm", "baddbmm")))  # fmt: skip
        elif func is SDPA_CPU:
            self.matmuls += _attention(args[0].shape, args[1].shape, args[2].shape)
        elif func is SDPA_CPU_BACKWARD:
            self.matmuls += _attention_backward(args[1].shape, args[2].shape, args[3].shape)
        return func(*args, **kwargs)


@dataclass
class FlopReport:
    """What one run of a piece of work computed."""

    total: int  # FLOPs FlopCounterMode counted (matrix products, attention, convolutions)
    by_op: dict[str, int]  # the same per operation name ("mm", "addmm", "convolution", ...)
    matmuls: list[Matmul] = field(default_factory=list)  # every product the work ran, in order

    @property
    def matmul_flops(self) -> int:
        """FLOPs of the matrix products (attention's included): what `MatmulReplay` runs."""
        return sum(m.flops for m in self.matmuls)

    @property
    def matmul_share(self) -> float:
        return self.matmul_flops / self.total if self.total else 0.0


def count(fn) -> FlopReport:
    """Run `fn()` once and count its FLOPs and matrix products. The products' FLOPs must be what
    FlopCounterMode counted for them, or the log missed a kind of product: a RuntimeError."""
    log = MatmulLog()
    counter = FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION)
    with counter, log:
        fn()
    by_op = {str(op).split(".")[-1]: int(v) for op, v in counter.get_flop_counts().get("Global", {}).items()}
    report = FlopReport(total=int(counter.get_total_flops()), by_op=by_op, matmuls=log.matmuls)
    counted = sum(v for name, v in by_op.items() if name in MATMUL_NAMES)
    if counted != report.matmul_flops:
        raise RuntimeError(f"the matmul log holds {report.matmul_flops} FLOPs of products, FlopCounterMode "
                           f"counted {counted} ({by_op}): some kind of product was not recorded")  # fmt: skip
    return report


class MatmulReplay:
    """The recorded products on random float32 operands of their shapes and layouts (one set of operands
    per distinct product, reused by its repeats), to be run back to back by `run`."""

    def __init__(self, matmuls: list[Matmul], seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        operands: dict[Matmul, tuple] = {}
        self.calls = []
        for mm in matmuls:
            if mm not in operands:
                operands[mm] = self._operands(mm, gen)
            self.calls.append(operands[mm])
        self.flops = sum(m.flops for m in matmuls)

    @staticmethod
    def _operands(mm: Matmul, gen: torch.Generator) -> tuple:
        lead = (mm.batch,) if mm.batch > 1 else ()

        def operand(rows: int, cols: int, transposed: bool) -> torch.Tensor:
            if transposed:
                return torch.randn(*lead, cols, rows, generator=gen).transpose(-1, -2)
            return torch.randn(*lead, rows, cols, generator=gen)

        a, b = operand(mm.m, mm.k, mm.a_t), operand(mm.k, mm.n, mm.b_t)
        bias = torch.randn(mm.n, generator=gen) if mm.bias else None
        if mm.batch > 1:
            fn = torch.bmm if bias is None else (lambda x, y, c=bias[None, None]: torch.baddbmm(c, x, y))
        else:
            fn = torch.mm if bias is None else (lambda x, y, c=bias: torch.addmm(c, x, y))
        return fn, a, b

    def run(self) -> float:
        """Seconds of running every product once, in the recorded order."""
        t0 = time.perf_counter()
        for fn, a, b in self.calls:
            fn(a, b)
        return time.perf_counter() - t0
