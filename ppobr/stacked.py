"""K actor-critics of one shape trained as one: stacked parameters, batched matmuls, one Adam.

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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["StackedActorCritic", "StackedAdam", "MemberOptimizer", "EagerLearner", "StackedLearner"]

LOG_2PI = math.log(2 * math.pi)


class StackedActorCritic:
    """The parameters of K identically shaped MLP actor-critics as one ``[K, P]`` leaf."""

    def __init__(self, nets: Sequence[nn.Module]) -> None:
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
        self.flat = flat.requires_grad_(True)
        self.nets = list(nets)
        for k, net in enumerate(nets):
            self.bind(k, net)
        # which flat pieces are the actor's and critic's layers (nn.Linear weight, bias pairs)
        self._actor = self._layers("actor.")
        self._critic = self._layers("critic.")
        self._logstd = self.names.index("logstd") if "logstd" in self.names else None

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

    def _pieces(self) -> list[torch.Tensor]:
        return [p.view(self.K, *s) for p, s in zip(self.flat.split(self.sizes, dim=1), self.shapes)]

    @staticmethod
    def _mlp(pieces: list[torch.Tensor], layers: list[tuple[int, int]], x: torch.Tensor) -> torch.Tensor:
        for j, (w, b) in enumerate(layers):
            if pieces[w].shape[1] == 1:
                # a width-1 layer (the value head): a batched matmul with one output column
                # takes another kernel for K = 1 than for K > 1 and rounds differently; the
                # elementwise form gives every member the same bits whatever K is
                x = (x * pieces[w]).sum(-1, keepdim=True) + pieces[b].unsqueeze(1)
                continue
            x = torch.baddbmm(pieces[b].unsqueeze(1), x, pieces[w].transpose(1, 2))
            if j < len(layers) - 1:
                x = torch.tanh(x)
        return x

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log-prob, entropy, value), each ``[K, B]``, for ``obs [K, B, D]`` and the actions,
        through autograd op by op (the reference :meth:`evaluate_fused` is tested against)."""
        pieces = self._pieces()
        head = self._mlp(pieces, self._actor, obs)
        value = self._mlp(pieces, self._critic, obs).squeeze(-1)
        if self.discrete:
            logp_all = torch.log_softmax(head, dim=-1)
            logp = logp_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
            entropy = -(logp_all.exp() * logp_all).sum(-1)
            return logp, entropy, value
        logstd = pieces[self._logstd].unsqueeze(1)  # [K, 1, A]
        z = (actions - head) * torch.exp(-logstd)
        logp = (-0.5 * z * z - logstd - 0.5 * LOG_2PI).sum(-1)
        entropy = (logstd.squeeze(1) + 0.5 * (1.0 + LOG_2PI)).sum(-1, keepdim=True).expand(logp.shape)
        return logp, entropy, value

    def evaluate_fused(self, obs: torch.Tensor, actions: torch.Tensor):
        """:meth:`evaluate` as one autograd node with a hand-written backward.

        A minibatch of two 64-64 MLPs on 64 samples is almost all per-op overhead, and autograd
        adds a node per op and per parameter slice (each slice's backward scatters into a full
        ``[K, P]`` zero tensor). Here the forward runs without recording, keeps the activations,
        and the backward computes the gradient of the whole ``[K, P]`` row in a few batched
        matmuls per layer, straight into one tensor. Same values as :meth:`evaluate`; gradients
        equal to it up to float rounding (tested)."""
        return _FusedEvaluate.apply(self.flat, obs, actions, self)

    # ---- the fused path's forward and backward ------------------------------------------
    def _views(self) -> list[torch.Tensor]:
        # views of the leaf's storage: Adam steps it in place, so these always hold the
        # current weights and cost nothing to build again
        if getattr(self, "_cached_views", None) is None:
            self._cached_views = [p.view(self.K, *s) for p, s in
                                  zip(self.flat.detach().split(self.sizes, dim=1), self.shapes)]
        return self._cached_views

    def _forward_keep(self, obs: torch.Tensor, actions: torch.Tensor):
        """The forward of :meth:`evaluate_fused`, without recording, keeping what :meth:`_grad`
        needs: (pieces, saved, log-prob, entropy, value)."""
        pieces = self._views()
        head, saved_actor = self._mlp_keep(pieces, self._actor, obs)
        value, saved_critic = self._mlp_keep(pieces, self._critic, obs)
        if self.discrete:
            logp_all = torch.log_softmax(head, dim=-1)
            idx = actions.long().unsqueeze(-1)
            logp = logp_all.gather(-1, idx).squeeze(-1)
            p = logp_all.exp()
            entropy = -(p * logp_all).sum(-1)
            dist = (logp_all, p, entropy, idx)
        else:
            logstd = pieces[self._logstd]  # [K, A]
            inv_std = torch.exp(-logstd).unsqueeze(1)
            z = (actions - head) * inv_std
            logp = (-0.5 * z * z - logstd.unsqueeze(1) - 0.5 * LOG_2PI).sum(-1)
            entropy = (logstd + 0.5 * (1.0 + LOG_2PI)).sum(-1, keepdim=True).expand(logp.shape)
            dist = (z, inv_std)
        return pieces, (saved_actor, saved_critic, dist), logp, entropy, value.squeeze(-1)

    def _grad(self, pieces, saved, g_logp, g_entropy, g_value) -> torch.Tensor:
        """The gradient ``[K, P]`` of a loss whose gradients with respect to the log-probs,
        entropies and values (``[K, B]`` each, or None for none) are given."""
        saved_actor, saved_critic, dist = saved
        K, B = self.K, saved_actor[0][0].shape[1]
        grads: list[torch.Tensor | None] = [None] * len(self.sizes)
        gl = (torch.zeros(K, B) if g_logp is None else g_logp).unsqueeze(-1)
        if self.discrete:
            logp_all, p, entropy, idx = dist
            # d log p(a) / d logits = onehot(a) - p;  d H / d logits = -p (log p + H)
            g_head = (p * -gl).scatter_add_(-1, idx, gl)
            if g_entropy is not None:
                g_head = g_head - p * (logp_all + entropy.unsqueeze(-1)) * g_entropy.unsqueeze(-1)
        else:
            z, inv_std = dist
            # d log p / d mean = z / std;  d log p / d logstd = z^2 - 1;  d H / d logstd = 1
            g_head = gl * z * inv_std
            g_logstd = (gl * torch.addcmul(_MINUS_ONE, z, z)).sum(1)
            if g_entropy is not None:
                g_logstd = g_logstd + g_entropy.sum(1, keepdim=True)
            grads[self._logstd] = g_logstd
        self._mlp_grad(pieces, self._actor, saved_actor, g_head, grads)
        gv = torch.zeros(K, B) if g_value is None else g_value
        self._mlp_grad(pieces, self._critic, saved_critic, gv.unsqueeze(-1), grads)
        return torch.cat([g.reshape(K, -1) for g in grads], 1)

    @torch.no_grad()
    def loss_and_grad(self, part: dict[str, torch.Tensor], adv: torch.Tensor, coef: torch.Tensor,
                      objective: Any, settings: Any):
        """One minibatch's PPO loss and its gradient with no autograd at all: the forward, the
        objective's own gradient with respect to the new log-probs (:meth:`Objective.member_grad
        <ppobr.core.Objective.member_grad>`), the value and entropy terms, then :meth:`_grad`.
        Returns (loss, policy loss, value loss, entropy, approx KL, clip fraction), each ``[K]``,
        and the gradient ``[K, P]``; the terms equal :func:`ppobr.core.update_members`'s autograd
        path's, the gradient up to float rounding (tested)."""
        pieces, saved, logp, entropy, value = self._forward_keep(part["obs"], part["act"])
        n = logp.shape[1]
        pg, g_logp, clip_frac, approx_kl = objective.member_grad(logp, part["logp"], adv, coef)
        d = value - part["ret"]
        err = d * d
        g_err = d  # d (0.5 * err) / d value
        if settings.value_clip is not None:
            old = part["value"]
            step = value - old
            inside = step.abs() <= settings.value_clip
            dc = old + step.clamp(-settings.value_clip, settings.value_clip) - part["ret"]
            err_clipped = dc * dc
            use_clipped = err_clipped > err
            err = torch.maximum(err, err_clipped)
            g_err = torch.where(use_clipped, dc * inside, d)
        v_loss = 0.5 * err.mean(1)
        ent = entropy.mean(1)
        loss = pg - settings.ent_coef * ent + settings.vf_coef * v_loss
        g_value = g_err * (settings.vf_coef / n)
        g_entropy = torch.full_like(entropy, -settings.ent_coef / n) if settings.ent_coef else None
        grad = self._grad(pieces, saved, g_logp, g_entropy, g_value)
        return (loss, pg, v_loss, ent, approx_kl, clip_frac), grad

    @staticmethod
    def _mlp_keep(pieces, layers, x):
        """The MLP forward, keeping what the backward needs: per layer its input and, for a
        hidden layer, ``1 - tanh^2`` (the activation's derivative)."""
        saved = []
        last = len(layers) - 1
        for j, (w, b) in enumerate(layers):
            W, B = pieces[w], pieces[b]
            if W.shape[1] == 1:  # the value head, elementwise as in :meth:`_mlp`
                saved.append((x, None))
                x = (x * W).sum(-1, keepdim=True) + B.unsqueeze(1)
                continue
            y = torch.baddbmm(B.unsqueeze(1), x, W.transpose(1, 2))
            if j < last:
                y = torch.tanh(y)
                saved.append((x, torch.addcmul(_ONE, y, y, value=-1.0)))
            else:
                saved.append((x, None))
            x = y
        return x, saved

    @staticmethod
    def _mlp_grad(pieces, layers, saved, g, grads) -> None:
        for j in range(len(layers) - 1, -1, -1):
            w, b = layers[j]
            x, dact = saved[j]
            W = pieces[w]
            if dact is not None:
                g = g * dact
            if W.shape[1] == 1:
                grads[w] = (g * x).sum(1, keepdim=True)
                grads[b] = g.sum(1)
                if j:
                    g = g * W
                continue
            grads[w] = torch.bmm(g.transpose(1, 2), x)
            grads[b] = g.sum(1)
            if j:
                g = torch.bmm(g, W)


_ONE = torch.ones(())


class _FusedEvaluate(torch.autograd.Function):
    """(log-prob, entropy, value) of a :class:`StackedActorCritic`, with its own backward."""

    @staticmethod
    def forward(ctx, flat, obs, actions, net):
        pieces, saved, logp, entropy, value = net._forward_keep(obs, actions)
        ctx.state = (net, pieces, saved)
        return logp, entropy, value

    @staticmethod
    def backward(ctx, g_logp, g_entropy, g_value):
        net, pieces, saved = ctx.state
        ctx.state = None
        return net._grad(pieces, saved, g_logp, g_entropy, g_value), None, None, None


_MINUS_ONE = -torch.ones(())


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
        denom = (self.exp_avg_sq.sqrt() / torch.tensor(bc2_sqrt).unsqueeze(1)).add_(self.eps)
        self.param.addcdiv_(self.exp_avg * torch.tensor(step_size).unsqueeze(1), denom, value=-1.0)

    # ---- one member's state in torch.optim.Adam's format ------------------------------
    def member_state_dict(self, k: int, sizes: Sequence[int], shapes: Sequence[torch.Size]) -> dict[str, Any]:
        state: dict[int, dict[str, torch.Tensor]] = {}
        if self.steps[k] > 0:
            m = self.exp_avg[k].split(list(sizes))
            v = self.exp_avg_sq[k].split(list(sizes))
            for i, shape in enumerate(shapes):
                state[i] = {"step": torch.tensor(float(self.steps[k])),
                            "exp_avg": m[i].reshape(shape).clone(), "exp_avg_sq": v[i].reshape(shape).clone()}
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
        self.exp_avg[k].copy_(torch.cat(m))
        self.exp_avg_sq[k].copy_(torch.cat(v))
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
    """What :func:`ppobr.core.update_epochs` steps: K MLP members in one stacked network."""

    def __init__(self, nets: Sequence[nn.Module], lr: float) -> None:
        self.net = StackedActorCritic(nets)
        self.K = self.net.K
        self.adam = StackedAdam(self.net.flat, lr)
        self.optimizers = [MemberOptimizer(self.adam, k, self.net) for k in range(self.K)]

    def forward(self, part: dict[str, torch.Tensor]):
        return self.net.evaluate_fused(part["obs"], part["act"])

    def loss_and_grad(self, part, adv, coef, objective, settings):
        return self.net.loss_and_grad(part, adv, coef, objective, settings)

    def set_grad(self, grad: torch.Tensor) -> None:
        self.net.flat.grad = grad

    def zero_grad(self) -> None:
        self.adam.zero_grad()

    def clip_and_step(self, active: torch.Tensor, max_norm: float, all_active: bool = False) -> None:
        self.adam.clip_and_step(active, max_norm, all_active)


class EagerLearner:
    """One ordinary ``nn.Module`` and its ``torch.optim`` optimizer, as a population of one
    (the Atari CNN and the multi-agent networks)."""

    K = 1

    def __init__(self, forward, optimizer: torch.optim.Optimizer) -> None:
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
            from ppobr.core import clip_grad_norm

            clip_grad_norm(self.params, max_norm)
            self.optimizer.step()
