"""What the update engine steps: the learners, and K networks of one shape trained as one.

A minibatch step of two 64-64 MLPs on 64 samples is almost all per-op overhead, so K runs of
the same shape cost little more than one when their parameters live in one tensor and every
layer is a single batched matmul (``torch.baddbmm`` over the member axis). This is what a
population (``ppobr train --seeds 1 2 3``) trains on, and a single MLP run is a population of
one, so both take the same code path.

* :class:`StackedActorCritic` — the parameters of K :class:`~ppobr.ppo.networks.MLPActorCritic`
  in one ``[K, P]`` leaf tensor. Each member's own network keeps working (rollout, evaluation,
  ``state_dict``): its parameters become views of its row, so they always hold the current
  weights.
* :class:`StackedAdam` — Adam on the ``[K, P]`` tensor with per-member step counts, learning
  rates and an ``active`` mask (a member that stopped for ``target_kl``, finished or diverged is
  not stepped at all, exactly as if its own optimizer had not been called); the global grad-norm
  clip is per member (per row), never across the population.
* :class:`MemberOptimizer` — one member's view of that Adam with the ``torch.optim.Adam``
  interface the trainers and checkpoints use (``param_groups[0]["lr"]``, ``state_dict()`` in
  Adam's own format, so member checkpoints are ordinary run checkpoints).
* :class:`StackedLearner` and :class:`EagerLearner` — what :func:`ppobr.engine.update_members`
  steps: the stacked MLPs (with the fast update of :mod:`ppobr.fast` where it applies), or one
  ordinary ``nn.Module`` with its ``torch.optim`` optimizer (the Atari CNN, the multi-agent
  networks).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from ppobr.fast import loss_and_grad as fast_loss_and_grad  # (a learner's `fast` flag shadows the module)
from ppobr.functional import categorical_log_prob_entropy, gaussian_entropy, gaussian_log_prob, stacked_mlp

__all__ = ["StackedActorCritic", "StackedAdam", "MemberOptimizer", "StackedLearner", "EagerLearner",
           "clip_grad_norm", "compiled"]


def compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``torch.compile(fn)`` for ``--compile``: static shapes (every minibatch of an update has
    the same size), compiled on first call. The results equal the eager ones up to float
    rounding (the compiler fuses and reorders elementwise ops and reductions)."""
    return torch.compile(fn, dynamic=False)


def clip_grad_norm(params: Sequence[torch.Tensor], max_norm: float) -> None:
    """Global grad-norm clip as ``torch.nn.utils.clip_grad_norm_``, in four fused ops (it is a
    noticeable share of a minibatch step on these small networks)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, (max_norm / (total + 1e-6)).clamp(max=1.0))


class StackedActorCritic:
    """The parameters of K identically shaped MLP actor-critics as one ``[K, P]`` leaf."""

    def __init__(self, nets: Sequence[nn.Module], device: str | torch.device = "cpu") -> None:
        if not nets:
            raise ValueError("a population needs at least one member")
        self.names: list[str] = [n for n, _ in nets[0].named_parameters()]
        self.shapes: list[torch.Size] = [p.shape for _, p in nets[0].named_parameters()]
        for k, net in enumerate(nets[1:], 1):
            shapes = [p.shape for _, p in net.named_parameters()]
            if shapes != self.shapes:
                raise ValueError(f"member {k}'s network has other shapes than member 0's: a population "
                                 "shares everything that sets a tensor shape (env, hidden sizes)")
        self.sizes = [s.numel() for s in self.shapes]
        self.K = len(nets)
        self.discrete = bool(nets[0].discrete)
        with torch.no_grad():
            flat = torch.stack([torch.cat([p.detach().reshape(-1) for p in net.parameters()]) for net in nets])
        self.flat = flat.to(device).requires_grad_(True)
        self.nets = list(nets)
        for k, net in enumerate(nets):
            self.bind(k, net)
        # which flat pieces are the actor's and critic's layers (nn.Linear weight, bias pairs)
        self.actor_layers = self._layers("actor.")
        self.critic_layers = self._layers("critic.")
        self.logstd_index = self.names.index("logstd") if "logstd" in self.names else None
        self._views: list[torch.Tensor] | None = None

    def bind(self, k: int, net: nn.Module) -> None:
        """Make ``net``'s parameters views of row ``k`` (they share its memory from now on)."""
        off = 0
        row = self.flat.data[k]
        for p, n, shape in zip(net.parameters(), self.sizes, self.shapes, strict=True):
            p.data = row[off:off + n].view(shape)
            off += n

    def _layers(self, prefix: str) -> list[tuple[int, int]]:
        idx = [i for i, n in enumerate(self.names) if n.startswith(prefix)]
        return [(idx[i], idx[i + 1]) for i in range(0, len(idx), 2)]

    def parameters(self) -> list[torch.Tensor]:
        return [self.flat]

    def views(self) -> list[torch.Tensor]:
        """Each parameter as ``[K, ...]``, views of the leaf's storage with no autograd history
        (Adam steps it in place, so these always hold the current weights and cost nothing to
        build again): what the fast update reads."""
        if self._views is None:
            self._views = [p.view(self.K, *s) for p, s in
                           zip(self.flat.detach().split(self.sizes, dim=1), self.shapes)]
        return self._views

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log-prob, entropy, value), each ``[K, B]``, for ``obs [K, B, D]`` and the actions,
        through autograd and the reference math of :mod:`ppobr.functional`."""
        pieces = [p.view(self.K, *s) for p, s in zip(self.flat.split(self.sizes, dim=1), self.shapes)]
        head = stacked_mlp([(pieces[w], pieces[b]) for w, b in self.actor_layers], obs)
        value = stacked_mlp([(pieces[w], pieces[b]) for w, b in self.critic_layers], obs).squeeze(-1)
        if self.discrete:
            logp, entropy = categorical_log_prob_entropy(head, actions)
            return logp, entropy, value
        logstd = pieces[self.logstd_index]  # [K, A]
        logp = gaussian_log_prob(head, logstd.unsqueeze(1), actions)
        entropy = gaussian_entropy(logstd).unsqueeze(1).expand(logp.shape)
        return logp, entropy, value


class StackedAdam:
    """Adam (``eps`` 1e-5, as the PPO references) on a ``[K, P]`` tensor, one row per member."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-5) -> None:
        self.param = param
        K = param.shape[0]
        self.betas, self.eps = betas, eps
        self.lr = [float(lr)] * K
        self.exp_avg = torch.zeros_like(param, requires_grad=False)
        self.exp_avg_sq = torch.zeros_like(param, requires_grad=False)
        self.steps = [0] * K

    def zero_grad(self) -> None:
        self.param.grad = None

    @torch.no_grad()
    def clip_and_step(self, active: torch.Tensor, max_norm: float, all_active: bool = False) -> None:
        """Clip each active member's gradient to ``max_norm`` (its own global norm), then step
        the active members only; inactive rows are left exactly as they were. ``all_active``
        (every member steps, the common case) takes a path with fewer ops."""
        b1, b2 = self.betas
        g = self.param.grad
        norm = torch.linalg.vector_norm(g, dim=1, keepdim=True)
        scale = (max_norm / (norm + 1e-6)).clamp_(max=1.0)
        flags = [True] * len(self.lr) if all_active else active.tolist()
        for k, on in enumerate(flags):
            if on:
                self.steps[k] += 1
        # per-member bias corrections in Python floats, as torch.optim.Adam computes them
        step_size, bc2_sqrt = [], []
        for k, on in enumerate(flags):
            t = max(self.steps[k], 1)
            step_size.append(self.lr[k] / (1 - b1 ** t) if on else 0.0)
            bc2_sqrt.append(math.sqrt(1 - b2 ** t))
        if all_active:
            g = g.mul_(scale)
            self.exp_avg.lerp_(g, 1 - b1)
            self.exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
        else:
            on = active.unsqueeze(1)
            g = torch.where(on, g * scale, 0.0)
            a = on.to(g.dtype)
            self.exp_avg.lerp_(g, a * (1 - b1))
            self.exp_avg_sq.lerp_(g * g, a * (1 - b2))
        dev = self.param.device
        denom = (self.exp_avg_sq.sqrt() / torch.tensor(bc2_sqrt, device=dev).unsqueeze(1)).add_(self.eps)
        self.param.addcdiv_(self.exp_avg * torch.tensor(step_size, device=dev).unsqueeze(1), denom, value=-1.0)

    # ---- one member's state in torch.optim.Adam's format ------------------------------
    def member_state_dict(self, k: int, sizes: Sequence[int], shapes: Sequence[torch.Size]) -> dict[str, Any]:
        state: dict[int, dict[str, torch.Tensor]] = {}
        if self.steps[k] > 0:
            m = self.exp_avg[k].split(list(sizes))
            v = self.exp_avg_sq[k].split(list(sizes))
            for i, shape in enumerate(shapes):  # on the CPU: a checkpoint resumes on any device
                state[i] = {"step": torch.tensor(float(self.steps[k])),
                            "exp_avg": m[i].reshape(shape).cpu().clone(),
                            "exp_avg_sq": v[i].reshape(shape).cpu().clone()}
        group = {"lr": self.lr[k], "betas": self.betas, "eps": self.eps, "weight_decay": 0,
                 "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
                 "differentiable": False, "fused": None, "decoupled_weight_decay": False,
                 "params": list(range(len(shapes)))}
        return {"state": state, "param_groups": [group]}

    @torch.no_grad()
    def load_member_state_dict(self, k: int, sd: dict[str, Any], sizes: Sequence[int]) -> None:
        groups = sd.get("param_groups") or [{}]
        if len(groups) != 1 or len(groups[0].get("params", [])) != len(sizes):
            raise ValueError(f"the optimizer state has {sum(len(g.get('params', [])) for g in groups)} "
                             f"parameters, this network has {len(sizes)}")
        self.lr[k] = float(groups[0].get("lr", self.lr[k]))
        state = sd.get("state", {})
        if not state:
            self.exp_avg[k].zero_()
            self.exp_avg_sq[k].zero_()
            self.steps[k] = 0
            return
        m, v = [], []
        for i, n in enumerate(sizes):
            s = state[i] if i in state else state[str(i)]
            if s["exp_avg"].numel() != n:
                raise ValueError(f"optimizer state of parameter {i} has {s['exp_avg'].numel()} values, "
                                 f"the network's has {n}")
            m.append(s["exp_avg"].reshape(-1))
            v.append(s["exp_avg_sq"].reshape(-1))
            step = float(s["step"])
        self.exp_avg[k].copy_(torch.cat(m).to(self.exp_avg.device))
        self.exp_avg_sq[k].copy_(torch.cat(v).to(self.exp_avg_sq.device))
        self.steps[k] = int(step)


class MemberOptimizer:
    """One member's view of a :class:`StackedAdam`, with the parts of ``torch.optim.Adam``'s
    interface that the trainers and checkpoints use."""

    def __init__(self, adam: StackedAdam, k: int, net: StackedActorCritic) -> None:
        self.adam, self.k, self.net = adam, k, net
        self.param_groups = [_LrGroup(adam, k)]

    def state_dict(self) -> dict[str, Any]:
        return self.adam.member_state_dict(self.k, self.net.sizes, self.net.shapes)

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.adam.load_member_state_dict(self.k, sd, self.net.sizes)

    def zero_grad(self, set_to_none: bool = True) -> None:  # pragma: no cover - API parity
        self.adam.zero_grad()


class _LrGroup(dict):
    """``param_groups[0]``: reads and writes the member's learning rate in the stacked Adam."""

    def __init__(self, adam: StackedAdam, k: int) -> None:
        super().__init__()
        self._adam, self._k = adam, k

    def __getitem__(self, key: str) -> Any:
        if key == "lr":
            return self._adam.lr[self._k]
        raise KeyError(key)

    def __setitem__(self, key: str, value: Any) -> None:
        if key != "lr":
            raise KeyError(key)
        self._adam.lr[self._k] = float(value)


# ---------------------------------------------------------------------------- learners
class StackedLearner:
    """K MLP members in one stacked network and one :class:`StackedAdam`. ``fast``: take the
    hand-written gradient of :mod:`ppobr.fast` wherever it covers the objective and the batch.
    ``compile``: both the fast gradient and the autograd forward go through :func:`compiled`."""

    def __init__(self, nets: Sequence[nn.Module], lr: float, fast: bool = True,
                 device: str | torch.device = "cpu", compile: bool = False) -> None:
        self.net = StackedActorCritic(nets, device)
        self.K = self.net.K
        self.fast = fast
        self.compile = compile
        self.adam = StackedAdam(self.net.flat, lr)
        self.optimizers = [MemberOptimizer(self.adam, k, self.net) for k in range(self.K)]
        self._evaluate = compiled(self.net.evaluate) if compile else self.net.evaluate
        self._loss_and_grad = compiled(fast_loss_and_grad) if compile else fast_loss_and_grad

    def forward(self, part: dict[str, torch.Tensor]):
        return self._evaluate(part["obs"], part["act"])

    def loss_and_grad(self, part, adv, coef, objective, settings, coef_high=None):
        return self._loss_and_grad(self.net, part, adv, coef, objective, settings, coef_high)

    def set_grad(self, grad: torch.Tensor) -> None:
        self.net.flat.grad = grad

    def zero_grad(self) -> None:
        self.adam.zero_grad()

    def clip_and_step(self, active: torch.Tensor, max_norm: float, all_active: bool = False) -> None:
        self.adam.clip_and_step(active, max_norm, all_active)


class EagerLearner:
    """One ordinary ``nn.Module`` and its ``torch.optim`` optimizer, as a population of one
    (the Atari CNN, the networks built from other spaces, a user's ``policy=`` module, the
    multi-agent networks); always autograd."""

    K = 1
    fast = False

    def __init__(self, forward: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, ...]],
                 optimizer: torch.optim.Optimizer) -> None:
        self._forward = forward
        self.optimizer = optimizer
        self.params = [p for g in optimizer.param_groups for p in g["params"] if p.requires_grad]

    def forward(self, part: dict[str, torch.Tensor]):
        out = self._forward({k: v[0] for k, v in part.items()})
        return tuple(t.unsqueeze(0) for t in out)

    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def clip_and_step(self, active: torch.Tensor, max_norm: float, all_active: bool = False) -> None:
        if all_active or bool(active[0]):
            clip_grad_norm(self.params, max_norm)
            self.optimizer.step()
