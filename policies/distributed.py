"""Data-parallel training over W local processes (torch.distributed, gloo on 127.0.0.1).

Why: one training process keeps one core busy (issue 11: "both cores").  With W workers each
steps `num_envs / W` of the environments and computes the gradient of its share of every
minibatch; the gradients, the statistics the update normalises with (advantages, the centred
entropy bonus) and the episode counts are summed across the workers.  So an update is the
single-process update over the union of the workers' rollouts: the same algorithm, only other
random streams (tests/test_distributed_training.py checks the equality).  Nothing is pickled:
only tensors cross between the workers.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Workers:
    """This process's place among the training workers; world 1 is a plain single process
    (every collective a no-op)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """The worker that writes checkpoints, the CSV and the progress bar."""
        return self.rank == 0

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        """`tensor` summed over the workers, in place."""
        if self.world > 1:
            torch.distributed.all_reduce(tensor)
        return tensor

    def total(self, value: float | torch.Tensor) -> float:
        """A scalar summed over the workers."""
        return float(self.sum_(torch.tensor([float(value)], dtype=torch.float64))[0])

    def sum_gradients(self, parameters) -> None:
        """Every parameter's gradient summed over the workers (one collective); a missing
        gradient counts as zero."""
        if self.world == 1:
            return
        params = [p for p in parameters if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        torch.distributed.all_reduce(flat)
        at = 0
        for p in params:
            n = p.numel()
            p.grad.copy_(flat[at : at + n].view_as(p))
            at += n

    def agree(self, flag: bool) -> bool:
        """The main worker's decision, for every worker (e.g. "checkpoint now")."""
        if self.world == 1:
            return flag
        tensor = torch.tensor([1 if flag and self.main else 0], dtype=torch.int64)
        torch.distributed.broadcast(tensor, src=0)
        return bool(tensor[0])

    def gather_generators(self, generator: torch.Generator) -> list[torch.Tensor]:
        """Every worker's generator state, in rank order (for the checkpoint)."""
        state = generator.get_state()
        if self.world == 1:
            return [state]
        states = [torch.empty_like(state) for _ in range(self.world)]
        torch.distributed.all_gather(states, state)
        return states


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for the workers' rendezvous)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def join(rank: int, world: int, port: int, timeout_s: float = 600.0) -> Workers:
    """Join the workers' process group (gloo over 127.0.0.1:port); world 1 joins nothing."""
    if world > 1:
        from datetime import timedelta

        torch.distributed.init_process_group(
            "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
            timeout=timedelta(seconds=timeout_s))
    return Workers(rank, world)


def leave(workers: Workers) -> None:
    """Leave together: rank 0 hosts the group's TCP store, and a rank still tearing down when
    it exits dies in gloo's threads ("terminate called without an active exception", seen
    under load), so every rank first waits at a barrier for the others.  Rank 0 may pass the
    barrier and close the store while another rank's barrier is still answering it; that rank
    then reads "Connection closed by peer" (seen after a SIGTERM with --workers 2), which only
    says that the others have left too."""
    if workers.world > 1 and torch.distributed.is_initialized():
        try:
            torch.distributed.barrier()
        except RuntimeError:
            pass
        finally:
            torch.distributed.destroy_process_group()
