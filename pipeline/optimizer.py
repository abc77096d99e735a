"""AdamW for the training loop and MAML: ``torch.optim.AdamW(fused=True)``'s update, without
``torch.optim``.

Building any ``torch.optim`` optimizer imports ``torch._dynamo`` (its ``step`` and ``zero_grad``
are wrapped to stay out of compiled graphs): 1.8 s of every training process's start on a 2-core
CPU, and ``dvc repro`` starts over twenty of them. :class:`AdamW` makes the call that
``torch.optim.AdamW(fused=True)`` makes (ATen's fused AdamW kernel, the same arguments, the step
counts kept as float tensors the same way), so its updates are the same bits
(``tests/test_optimizer.py``); the kernel is there for the CPU and CUDA since torch 2.4. It has
one parameter group; the training loop sets ``lr`` before each step (the schedule), and
GradScaler drives it as it drives torch's optimizers (``param_groups``, ``step``).
"""

from __future__ import annotations

import torch


class AdamW:
    """One parameter group, decoupled weight decay; ``state_dict`` / ``load_state_dict`` for resuming."""

    def __init__(self, params, lr: float, weight_decay: float = 0.0, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        if not self.params:
            raise ValueError("AdamW got an empty parameter list")
        self.param_groups = [{"params": self.params, "lr": lr, "weight_decay": weight_decay, "betas": betas,
                              "eps": eps}]
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    @property
    def lr(self) -> float:
        return self.param_groups[0]["lr"]

    @lr.setter
    def lr(self, value: float) -> None:
        self.param_groups[0]["lr"] = value

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        steps = [self.steps[i] for i in live]
        torch._foreach_add_(steps, 1)
        torch._fused_adamw_([self.params[i] for i in live], [self.params[i].grad for i in live],
                            [self.exp_avg[i] for i in live], [self.exp_avg_sq[i] for i in live], [], steps,
                            amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
                            weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                            grad_scale=None, found_inf=None)

    def state_dict(self) -> dict:
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {"group": group, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        if len(state["exp_avg"]) != len(self.params):
            raise ValueError(f"optimizer state for {len(state['exp_avg'])} parameters, this model has "
                             f"{len(self.params)}")
        self.param_groups[0].update(state["group"])
        for mine, saved in ((self.exp_avg, state["exp_avg"]), (self.exp_avg_sq, state["exp_avg_sq"]),
                            (self.steps, state["steps"])):
            for tensor, value in zip(mine, saved):
                tensor.copy_(value)
