"""Low-rank adapters of a frozen ``nn.Linear`` (W0, b0): LoRA, VeRA, DV-LoRA, RVLoRA.

With s = alpha / r, A (r×in), B (out×r), u (r), v (out):

- LoRA   (Hu et al.):      h = W0·x + b0 + s · B·A·x                       trains A, B
- RVLoRA (EndoUFM eq. 2):  h = W0·x + b0 + s · diag(v)·B·diag(u)·A·x       trains A, B; u, v frozen random
- DV-LoRA (EndoDAC):       same formula; trains A, B for ``warmup_steps`` steps (u, v frozen), then A, B
                           freeze and u, v train (``set_step``); ``warmup_steps=None``: never switches
                           (u, v never train, as the EndoUFM authors' trainer runs it)
- VeRA   (Kopiczko et al.): h = W0·x + b0 + s · diag(b)·B·diag(d)·A·x      A, B frozen random, shared by
                           all adapted layers of the same shape in one ``attach_adapters`` call; trains
                           d (r, init 0.1) and b (out, init 0)

Inits: A kaiming_uniform(a=√5), B zeros (so every adapter is the identity at init); VeRA's shared A and B
kaiming_uniform(a=√5). The u/v vectors (``init``): "kaiming_uniform" = kaiming_uniform(a=√5) on an (n,1)
view, i.e. U(−1, 1) (the authors'); "kaiming_normal" = kaiming_normal(a=√5) on (n,1), i.e. N(0, 1/3) (same
variance); "uniform" = U(0, 1) (``nn.init.uniform_``'s default).

Each adapter keeps the wrapped layer as ``.base`` (``base.weight``, ``base.bias``), lists the tensors that
train at any point of a run in ``trainable_parameters()`` and every tensor it adds (trained or frozen random)
in ``own_parameters()``, switches phases in ``set_step(step)`` and
folds itself into a plain ``nn.Linear`` with ``merged()`` (no inference latency).
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

__all__ = [
    "ADAPTER_KINDS",
    "VECTOR_INITS",
    "Adapter",
    "LoRALinear",
    "VeRALinear",
    "DVLoRALinear",
    "RVLoRALinear",
    "attach_adapters",
    "merge_adapters",
    "find_adapters",
    "init_vector_",
]

ADAPTER_KINDS = ("none", "lora", "vera", "dvlora", "rvlora")
VECTOR_INITS = ("kaiming_uniform", "kaiming_normal", "uniform")


def init_vector_(vec: torch.Tensor, init: str) -> torch.Tensor:
    """Initialise a 1-D scaling vector in place (see the module docstring for the distributions)."""
    with torch.no_grad():
        col = vec.view(-1, 1)  # (n, 1): fan_in 1, as the authors' (n, 1) parameters
        if init == "kaiming_uniform":
            nn.init.kaiming_uniform_(col, a=math.sqrt(5))
        elif init == "kaiming_normal":
            nn.init.kaiming_normal_(col, a=math.sqrt(5))
        elif init == "uniform":
            nn.init.uniform_(col)
        else:
            raise ValueError(f"adapter_init must be one of {VECTOR_INITS}, got {init!r}")
    return vec


def _check_base(base: nn.Module, rank: int, alpha: float) -> None:
    if not isinstance(base, nn.Linear):
        raise TypeError(f"an adapter wraps an nn.Linear, got {type(base).__name__}")
    if int(rank) != rank or rank < 1:
        raise ValueError(f"adapter rank must be a positive integer, got {rank!r}")
    if not math.isfinite(alpha):
        raise ValueError(f"adapter alpha must be finite, got {alpha!r}")


class Adapter(nn.Module):
    """Base of the adapters: ``base`` (the frozen nn.Linear), ``rank``, ``alpha``, ``scaling`` = alpha/rank.

    forward: …×in → …×out = base(x) + scaling · diag(v)·B·diag(u)·A·x for the subclass's (A, B, u, v).
    """

    kind: str = ""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__()
        _check_base(base, rank, alpha)
        self.base = base
        self.rank = int(rank)
        self.alpha = float(alpha)
        self.scaling = self.alpha / self.rank

    @property
    def in_features(self) -> int:
        return self.base.in_features

    @property
    def out_features(self) -> int:
        return self.base.out_features

    def _factors(self) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor], Optional[torch.Tensor]]:
        """(A r×in, B out×r, u r or None, v out or None)."""
        raise NotImplementedError

    def adapter_output(self, x: torch.Tensor) -> torch.Tensor:
        """The low-rank term alone: …×in → …×out."""
        A, B, u, v = self._factors()
        z = torch.nn.functional.linear(x, A)
        if u is not None:
            z = z * u
        z = torch.nn.functional.linear(z, B)
        if v is not None:
            z = z * v
        return z * self.scaling

    def delta_weight(self) -> torch.Tensor:
        """ΔW = scaling · diag(v)·B·diag(u)·A, out×in."""
        A, B, u, v = self._factors()
        if u is not None:
            A = u[:, None] * A
        if v is not None:
            B = v[:, None] * B
        return self.scaling * (B @ A)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + self.adapter_output(x)

    def trainable_parameters(self) -> List[nn.Parameter]:
        """Every tensor of this adapter that trains at some point of a run (never ``base``)."""
        raise NotImplementedError

    def own_parameters(self) -> List[nn.Parameter]:
        """Every tensor this adapter adds to its base layer (A, B, u, v; VeRA's shared A, B, d, b), trained or
        frozen: none of them is in a pretrained file, so a checkpoint must hold them all."""
        base = {id(p) for p in self.base.parameters()}
        return [p for p in self.parameters() if id(p) not in base]

    def set_step(self, step: int) -> None:
        """Switch phase-dependent ``requires_grad`` flags (DV-LoRA); a no-op for the other kinds."""

    @torch.no_grad()
    def merged(self) -> nn.Linear:
        """A plain nn.Linear with W0 + ΔW (same output within float tolerance)."""
        base = self.base
        out = nn.Linear(base.in_features, base.out_features, bias=base.bias is not None,
                        device=base.weight.device, dtype=base.weight.dtype)
        out.weight.copy_(base.weight + self.delta_weight().to(base.weight.dtype))
        out.weight.requires_grad_(base.weight.requires_grad)
        if base.bias is not None:
            out.bias.copy_(base.bias)
            out.bias.requires_grad_(base.bias.requires_grad)
        return out

    def extra_repr(self) -> str:
        return (f"kind={self.kind}, in={self.in_features}, out={self.out_features}, rank={self.rank}, "
                f"scaling={self.scaling:g}")


class LoRALinear(Adapter):
    """LoRA: trains ``lora_A`` (r×in, kaiming_uniform a=√5) and ``lora_B`` (out×r, zeros)."""

    kind = "lora"

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__(base, rank, alpha)
        dev, dt = base.weight.device, base.weight.dtype
        self.lora_A = nn.Parameter(torch.empty(self.rank, base.in_features, device=dev, dtype=dt))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, self.rank, device=dev, dtype=dt))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    def _factors(self):
        return self.lora_A, self.lora_B, None, None

    def trainable_parameters(self) -> List[nn.Parameter]:
        return [self.lora_A, self.lora_B]


class _VectorLoRA(Adapter):
    """LoRA factors plus scaling vectors ``vec_u`` (r) and ``vec_v`` (out), drawn per layer."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float, init: str = "kaiming_uniform") -> None:
        super().__init__(base, rank, alpha)
        dev, dt = base.weight.device, base.weight.dtype
        self.init = init
        self.lora_A = nn.Parameter(torch.empty(self.rank, base.in_features, device=dev, dtype=dt))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, self.rank, device=dev, dtype=dt))
        self.vec_u = nn.Parameter(torch.empty(self.rank, device=dev, dtype=dt))
        self.vec_v = nn.Parameter(torch.empty(base.out_features, device=dev, dtype=dt))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        init_vector_(self.vec_u, init)
        init_vector_(self.vec_v, init)

    def _factors(self):
        return self.lora_A, self.lora_B, self.vec_u, self.vec_v


class RVLoRALinear(_VectorLoRA):
    """RVLoRA (EndoUFM): trains A, B; the random vectors u, v stay frozen (counted, never trained)."""

    kind = "rvlora"

    def trainable_parameters(self) -> List[nn.Parameter]:
        return [self.lora_A, self.lora_B]


class DVLoRALinear(_VectorLoRA):
    """DV-LoRA (EndoDAC): A, B train for ``warmup_steps`` steps with u, v frozen; then A, B freeze and
    u, v train. ``trainable_parameters()`` lists all four; ``set_step`` sets their ``requires_grad``."""

    kind = "dvlora"

    def __init__(self, base: nn.Linear, rank: int, alpha: float, init: str = "kaiming_uniform",
                 warmup_steps: Optional[int] = 20000) -> None:
        super().__init__(base, rank, alpha, init)
        if warmup_steps is not None and (int(warmup_steps) != warmup_steps or warmup_steps < 0):
            raise ValueError(f"dvlora_warmup_steps must be a non-negative integer, got {warmup_steps!r}")
        self.warmup_steps = None if warmup_steps is None else int(warmup_steps)
        self.phase = "matrices"

    def trainable_parameters(self) -> List[nn.Parameter]:
        if self.warmup_steps is None:  # never switches (the EndoUFM authors' trainer): u, v never train
            return [self.lora_A, self.lora_B]
        return [self.lora_A, self.lora_B, self.vec_u, self.vec_v]

    def set_step(self, step: int) -> None:
        switched = self.warmup_steps is not None and step >= self.warmup_steps
        self.phase = "vectors" if switched else "matrices"
        train_matrices = self.phase == "matrices"
        for p, train in ((self.lora_A, train_matrices), (self.lora_B, train_matrices),
                         (self.vec_u, not train_matrices), (self.vec_v, not train_matrices)):
            p.requires_grad_(train)
            if not train:
                p.grad = None  # a stale gradient would let the optimiser keep moving a frozen tensor

    def extra_repr(self) -> str:
        return super().extra_repr() + f", warmup_steps={self.warmup_steps}, phase={self.phase}"


class VeRALinear(Adapter):
    """VeRA: frozen random ``vera_A`` (r×in) / ``vera_B`` (out×r), possibly shared with other layers;
    trains ``vec_d`` (r, init ``d_init``) and ``vec_b`` (out, init 0)."""

    kind = "vera"

    def __init__(self, base: nn.Linear, rank: int, alpha: float,
                 shared: Optional[Tuple[nn.Parameter, nn.Parameter]] = None, d_init: float = 0.1) -> None:
        super().__init__(base, rank, alpha)
        dev, dt = base.weight.device, base.weight.dtype
        if shared is None:
            A = nn.Parameter(torch.empty(self.rank, base.in_features, device=dev, dtype=dt), requires_grad=False)
            B = nn.Parameter(torch.empty(base.out_features, self.rank, device=dev, dtype=dt), requires_grad=False)
            nn.init.kaiming_uniform_(A, a=math.sqrt(5))
            nn.init.kaiming_uniform_(B, a=math.sqrt(5))
        else:
            A, B = shared
            if tuple(A.shape) != (self.rank, base.in_features) or tuple(B.shape) != (base.out_features, self.rank):
                raise ValueError(f"VeRA shared matrices {tuple(A.shape)}, {tuple(B.shape)} do not fit a "
                                 f"{base.in_features}→{base.out_features} layer of rank {self.rank}")
        self.vera_A = A
        self.vera_B = B
        self.vec_d = nn.Parameter(torch.full((self.rank,), float(d_init), device=dev, dtype=dt))
        self.vec_b = nn.Parameter(torch.zeros(base.out_features, device=dev, dtype=dt))

    def _factors(self):
        return self.vera_A, self.vera_B, self.vec_d, self.vec_b

    def trainable_parameters(self) -> List[nn.Parameter]:
        return [self.vec_d, self.vec_b]


def find_adapters(root: nn.Module) -> Dict[str, Adapter]:
    """Every adapter inside ``root`` by its dotted name (the root itself under "")."""
    return {name: m for name, m in root.named_modules() if isinstance(m, Adapter)}


def _replace(root: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


def attach_adapters(root: nn.Module, linear_names: Sequence[str], kind: str, rank: int, alpha: float,
                    init: str = "kaiming_uniform", dvlora_warmup_steps: Optional[int] = 20000) -> Dict[str, Adapter]:
    """Replace each named ``nn.Linear`` of ``root`` (dotted names, e.g. "blocks.3.mlp.fc1") by an adapter.

    ``kind`` ∈ {none, lora, vera, dvlora, rvlora}; "none" attaches nothing and returns {}. VeRA's frozen
    A, B are drawn once per (in, out) shape in this call and shared. Returns the adapters by name.
    """
    if kind not in ADAPTER_KINDS:
        raise ValueError(f"adapter kind must be one of {ADAPTER_KINDS}, got {kind!r}")
    if init not in VECTOR_INITS:
        raise ValueError(f"adapter_init must be one of {VECTOR_INITS}, got {init!r}")
    if kind == "none":
        return {}
    if len(set(linear_names)) != len(linear_names):
        raise ValueError(f"attach_adapters: names listed twice: {sorted(n for n in set(linear_names) if list(linear_names).count(n) > 1)}")
    bases: Dict[str, nn.Linear] = {}
    for name in linear_names:
        try:
            mod = root.get_submodule(name)
        except AttributeError:
            raise ValueError(f"attach_adapters: {type(root).__name__} has no submodule {name!r}") from None
        if isinstance(mod, Adapter):
            raise ValueError(f"attach_adapters: {name!r} already holds a {mod.kind} adapter")
        if not isinstance(mod, nn.Linear):
            raise ValueError(f"attach_adapters: {name!r} is a {type(mod).__name__}, not an nn.Linear")
        bases[name] = mod
    shared: Dict[Tuple[int, int], Tuple[nn.Parameter, nn.Parameter]] = {}
    out: Dict[str, Adapter] = {}
    for name, base in bases.items():
        if kind == "lora":
            adapter: Adapter = LoRALinear(base, rank, alpha)
        elif kind == "rvlora":
            adapter = RVLoRALinear(base, rank, alpha, init)
        elif kind == "dvlora":
            adapter = DVLoRALinear(base, rank, alpha, init, dvlora_warmup_steps)
        else:  # vera
            key = (base.in_features, base.out_features)
            adapter = VeRALinear(base, rank, alpha, shared.get(key))
            shared.setdefault(key, (adapter.vera_A, adapter.vera_B))
        _replace(root, name, adapter)
        out[name] = adapter
    return out


def merge_adapters(root: nn.Module) -> nn.Module:
    """Replace every adapter in ``root`` by its merged nn.Linear (in place); returns ``root``
    (or the merged Linear when ``root`` is itself an adapter)."""
    if isinstance(root, Adapter):
        return root.merged()
    for name, adapter in list(find_adapters(root).items()):
        _replace(root, name, adapter.merged())
    return root
