"""The two networks of WINFlowNets: the flow network F(s, a) and the retrieval network G(s', a).

Both are ReLU MLPs over the pair (state, action). Their first layer is split into a state part and
an action part (W [s; a] = W_s s + W_a a), so a state shared by many actions (the M candidates of
action selection, the K actions of an outflow) goes through the state part once and broadcasts:
the arithmetic is that of one Linear over the concatenation, without building the repeated input.
"""
from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

MATMUL_PRECISIONS = ("auto", "bf16", "ieee")
# CPU flags (Linux /proc/cpuinfo) of native bfloat16 matrix products; without them bf16 buys nothing: it
# cost twice float32 on an avx512f Xeon and ran as float32 on an AMD EPYC (docs/benchmarks.md, "Precision by CPU").
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})


@functools.lru_cache(maxsize=None)
def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> frozenset[str]:
    """The flags of the first CPU listed in cpuinfo; empty where there is no such file (not Linux).

    Read once per path: matmul_precision("auto") resolves through it on every call."""
    try:
        with open(cpuinfo, encoding="utf-8") as stream:
            for line in stream:
                if line.startswith("flags"):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        pass
    return frozenset()


def resolve_precision(precision: str, flags: frozenset[str] | None = None) -> str:
    """The matmul precision to run: "auto" is "bf16" where the CPU has native bf16 products, else "ieee"."""
    if precision != "auto":
        return precision
    return "bf16" if NATIVE_BF16_FLAGS & (cpu_flags() if flags is None else flags) else "ieee"


_precision_lock = threading.Lock()
_precision_users = 0
_precision_saved = ""


@contextmanager
def matmul_precision(precision: str) -> Iterator[None]:
    """float32 matrix products inside the block at `precision` (oneDNN, PyTorch's CPU backend; "auto" as resolve_precision).

    "bf16" lets oneDNN use bfloat16 for the float32 products; what that computes depends on the CPU.
    On an AMD EPYC with AVX512-BF16 it measured float32-accurate (F's log-flows within 5e-4 nats at
    flow_beta 100) and faster; factors truly rounded to bfloat16 would move them by about 1 nat
    (`bench/bench_learning.py precision` measures both on a CPU). Without native bf16 it is emulated
    (slower) or falls back to float32. Results reproduce bitwise only on the same kind of CPU.
    "ieee" is full float32.
    PyTorch's setting is process-wide: the first block to enter sets it and the last to leave
    restores it, so blocks of two threads (realtime acting and training) may overlap; they must ask
    for the same precision (matmul_precision is fixed for a running agent).
    """
    global _precision_users, _precision_saved
    precision = resolve_precision(precision)
    settings = torch.backends.mkldnn.matmul
    with _precision_lock:
        if _precision_users == 0:
            _precision_saved = settings.fp32_precision
            settings.fp32_precision = precision
        elif settings.fp32_precision != precision:
            raise RuntimeError(f"matmul precision {precision!r} asked for inside a {settings.fp32_precision!r} block")
        _precision_users += 1
    try:
        yield
    finally:
        with _precision_lock:
            _precision_users -= 1
            if _precision_users == 0:
                settings.fp32_precision = _precision_saved


def adam(parameters: Iterator[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam as F and G train with it: fused, one kernel over all tensors instead of a loop of small ops per
    tensor (half the step's CPU time in `bench/bench_update.py profile`; the same update up to float rounding)."""
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def load_adam_state(optimizer: torch.optim.Adam, state: dict) -> None:
    """A checkpoint's Adam state into `optimizer`, which keeps its own `fused`: the saved param groups carry the
    flag of the code that wrote them, and a checkpoint from before Adam was fused would load as the loop."""
    fused = [group["fused"] for group in optimizer.param_groups]
    optimizer.load_state_dict(state)
    for group, flag in zip(optimizer.param_groups, fused, strict=True):
        group["fused"] = flag


# A pass without autograd over more rows than about this many goes in slices: 4096 rows of 128 float32
# units are 2 MiB per layer output, an L2 cache or two (the outflow's 8448 rows: two slices; what they save
# is printed by `bench/bench_update.py forward`).
ROWS_PER_PASS = 4096


def _broadcasts_into(shape: torch.Size, into: torch.Size) -> bool:
    """True when a tensor of `shape` broadcasts to exactly `into` (it can be added to one in place).

    Plain tuple arithmetic: torch.broadcast_shapes (torch 2.13, CPU) takes about 30 us per call, a
    twentieth of an acting call at M = 1000, and its first call imports torch._refs (about 1 s).
    """
    return len(shape) <= len(into) and all(size in (1, target) for size, target in zip(reversed(shape), reversed(into)))


class _PairMLP(nn.Module):
    """ReLU MLP of (state, action) with broadcasting leading dimensions: state (..., 1 or n, S), action (..., n, A).

    layer_norm puts a LayerNorm before every ReLU (normalised critics train stably at higher update
    ratios: Ball et al. 2023, Nauman et al. 2024).
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: int, layers: int, out_dim: int,
                 layer_norm: bool = False) -> None:
        super().__init__()
        self.state_dim, self.layer_norm = state_dim, layer_norm
        self.state_in = nn.Linear(state_dim, hidden)
        self.action_in = nn.Linear(action_dim, hidden, bias=False)
        body: list[nn.Module] = []
        for _ in range(layers - 1):
            body += [nn.LayerNorm(hidden)] if layer_norm else []
            body += [nn.ReLU(), nn.Linear(hidden, hidden)]
        body += [nn.LayerNorm(hidden)] if layer_norm else []
        body += [nn.ReLU(), nn.Linear(hidden, out_dim)]
        self.body = nn.Sequential(*body)

    def scale_free_groups(self) -> list[list[nn.Parameter]]:
        """The parameters whose joint scale a LayerNorm cancels: each layer feeding one (the split first
        layer's two parts together). Empty without LayerNorm."""
        groups: list[list[nn.Parameter]] = []
        previous: list[nn.Parameter] = [self.state_in.weight, self.state_in.bias, self.action_in.weight]
        for layer in self.body:
            if isinstance(layer, nn.LayerNorm):
                groups.append(previous)
            elif isinstance(layer, nn.Linear):
                previous = [layer.weight, layer.bias]
        return groups

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return self.body(self.action_in(action) + self.state_in(state))
        return self._evaluate(state, action)

    def _evaluate(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The forward pass without autograd (acting, the outflow's child edges, G's parents): the same
        values as autograd's path up to float rounding, in about 0.6 of the nn.Module pass's time at the
        outflow's 8448 rows (docs/benchmarks.md, "The update's time"):
        - a layer that feeds a LayerNorm runs with its weights and bias less their means over its outputs,
          so it gives h - mean(h) itself, and the LayerNorm is left one pass for the variance and one for
          the scale;
        - sums, ReLUs and the scale go in place (each new tensor is a pass over memory; with autograd,
          in-place ops cost copies instead);
        - many rows go in slices of about ROWS_PER_PASS, so that each layer's output is still in the
          CPU's cache when the next layer reads it.
        """
        linears = [(layer.weight, layer.bias) for layer in self.body if isinstance(layer, nn.Linear)]
        state_in = (self.state_in.weight, self.state_in.bias, self.action_in.weight)
        if self.layer_norm:
            state_in = (*_centred(self.state_in.weight, self.state_in.bias), _centred(self.action_in.weight, None)[0])
            linears = [_centred(*params) for params in linears[:-1]] + linears[-1:]  # every layer but the last feeds one
        slices = round(action.numel() / action.shape[-1] / ROWS_PER_PASS)
        if slices > 1 and state.dim() == action.dim() and state.shape[0] == action.shape[0] > 1:
            size = -(-action.shape[0] // slices)
            return torch.cat([self._pass(state_in, linears, part_state, part_action)
                              for part_state, part_action in zip(state.split(size), action.split(size))])
        return self._pass(state_in, linears, state, action)

    def _pass(self, state_in: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
              linears: list[tuple[torch.Tensor, torch.Tensor]], state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        state_weight, state_bias, action_weight = state_in
        hidden = nn.functional.linear(action, action_weight)
        state_part = nn.functional.linear(state, state_weight, state_bias)
        if _broadcasts_into(state_part.shape, hidden.shape):
            hidden += state_part
        else:
            hidden = hidden + state_part
        linear = iter(linears)
        for layer in self.body:
            if isinstance(layer, nn.LayerNorm):
                hidden = _normalise_centred(hidden, layer)
            elif isinstance(layer, nn.ReLU):
                hidden = hidden.relu_()
            else:
                hidden = nn.functional.linear(hidden, *next(linear))
        return hidden


def _centred(weight: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A linear layer's weights and bias less their means over its outputs: the layer then computes
    h - mean(h) of what it computed (the mean of a linear map's outputs is the map by the mean weights)."""
    return weight - weight.mean(0), None if bias is None else bias - bias.mean()


def _normalise_centred(hidden: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """norm(hidden) for a hidden of mean 0 over its last axis (a _centred layer's output), in place:
    hidden / sqrt(mean(hidden^2) + eps) x weight + bias, as nn.LayerNorm computes it (its variance is the
    biased one)."""
    scale = torch.linalg.vector_norm(hidden, dim=-1, keepdim=True).square_().div_(hidden.shape[-1]).add_(norm.eps).rsqrt_()
    return hidden.mul_(scale).mul_(norm.weight).add_(norm.bias)


class FlowNetwork(_PairMLP):
    """F: (state, action) -> log edge flow log F(s, a), unbounded (the loss works in log space)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, layers: int, layer_norm: bool = False) -> None:
        super().__init__(state_dim, action_dim, hidden, layers, out_dim=1, layer_norm=layer_norm)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log-flows with the broadcast leading shape of state and action (no trailing 1)."""
        return super().forward(state, action).squeeze(-1)

    def members(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The one member's log-flows with a leading member axis of 1 (FlowEnsemble's interface)."""
        return self(state, action).unsqueeze(0)


class FlowEnsemble(nn.Module):
    """Several independently initialised flow networks; their smallest output is the flow (clipped double
    estimates: Fujimoto et al. 2018, SAC's twin critics).

    A maximum over noisy values is biased upward, and both the sampler's argmax and the soft value of
    the outflow are near-maxima at a large flow_beta; the minimum over members cancels that bias.
    Each member is trained towards the same target (members()).
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: int, layers: int, count: int,
                 layer_norm: bool = False) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.flows = nn.ModuleList(FlowNetwork(state_dim, action_dim, hidden, layers, layer_norm) for _ in range(count))

    def members(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each member's log-flows (count, broadcast leading shape)."""
        return torch.stack([flow(state, action) for flow in self.flows])

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' minimum, with the broadcast leading shape of state and action."""
        return self.members(state, action).amin(dim=0)


def flow_network(state_dim: int, action_dim: int, hidden: int, layers: int, heads: int,
                 layer_norm: bool = False) -> FlowNetwork | FlowEnsemble:
    """F as the config asks: one network, or an ensemble of `heads` whose minimum is the flow."""
    if heads == 1:
        return FlowNetwork(state_dim, action_dim, hidden, layers, layer_norm)
    return FlowEnsemble(state_dim, action_dim, hidden, layers, heads, layer_norm)


class RetrievalNetwork(_PairMLP):
    """G: (next state s', action a) -> the parent state s with T(s, a) = s'.

    It predicts the change s - s' and adds s' back: a parent is close to its child at a 0.02 s
    control step, so the network only has to learn the (small) inverse dynamics, and parts of the
    state that an action does not move (the target position) come out exact from the start.
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: int, layers: int) -> None:
        super().__init__(state_dim, action_dim, hidden, layers, out_dim=state_dim)

    def forward(self, next_state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return next_state + super().forward(next_state, action)
