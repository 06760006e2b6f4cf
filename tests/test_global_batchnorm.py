"""endoufm.distributed.GlobalBatchNorm2d under torchrun (2 gloo processes on CPU) against ``nn.BatchNorm2d`` of the
whole batch in one process: outputs, input and parameter gradients and running statistics, with ranks holding
batches of different sizes (the last batch of an epoch), in one collective per layer and step direction."""

import os
import textwrap

import torch
from ddp_launch import run_torchrun

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

WORKER = textwrap.dedent("""
    import sys

    import torch
    import torch.distributed as dist
    from torch import nn

    from endoufm.distributed import GlobalBatchNorm2d

    dist.init_process_group("gloo")
    rank = dist.get_rank()
    calls = []
    all_reduce = dist.all_reduce
    dist.all_reduce = lambda t, *a, **k: (calls.append(tuple(t.shape)), all_reduce(t, *a, **k))[1]
    data = torch.load(sys.argv[1])
    lo, hi = (0, 1) if rank == 0 else (1, 4)  # rank 0 holds 1 sample, rank 1 holds 3
    bn = GlobalBatchNorm2d(3, momentum=0.3)
    bn.load_state_dict(data["state"])
    bn.train()
    x = data["x"][lo:hi].clone().requires_grad_(True)
    y = bn(x)
    forward_calls = len(calls)
    (y * data["w"][lo:hi]).sum().backward()
    backward_calls = len(calls) - forward_calls
    for p in (bn.weight, bn.bias):
        all_reduce(p.grad)  # the whole batch's parameter gradient: the sum over the ranks' shares
    torch.save({"y": y.detach(), "x_grad": x.grad, "weight_grad": bn.weight.grad, "bias_grad": bn.bias.grad,
                "running_mean": bn.running_mean, "running_var": bn.running_var,
                "calls": (forward_calls, backward_calls)}, sys.argv[2] + f"_{rank}.pt")
    dist.destroy_process_group()
""")


def test_two_processes_normalise_with_the_whole_batch_in_one_collective(tmp_path):
    torch.manual_seed(0)
    ref = torch.nn.BatchNorm2d(3, momentum=0.3)
    with torch.no_grad():
        ref.weight.copy_(torch.tensor([0.5, 1.5, -1.0]))
        ref.bias.copy_(torch.tensor([0.1, -0.2, 0.3]))
    data = {"x": torch.randn(4, 3, 5, 6) * 2 + 1, "w": torch.randn(4, 3, 5, 6), "state": ref.state_dict()}
    torch.save(data, tmp_path / "data.pt")
    (tmp_path / "worker.py").write_text(WORKER)
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    result = run_torchrun(2, [str(tmp_path / "worker.py"), str(tmp_path / "data.pt"), str(tmp_path / "out")],
                          env=env, cwd=ROOT, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"out_{r}.pt") for r in range(2)]

    ref.train()
    x = data["x"].clone().requires_grad_(True)
    y = ref(x)
    (y * data["w"]).sum().backward()
    torch.testing.assert_close(torch.cat([r["y"] for r in ranks]), y.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.cat([r["x_grad"] for r in ranks]), x.grad, rtol=1e-4, atol=1e-5)
    for r in ranks:
        torch.testing.assert_close(r["weight_grad"], ref.weight.grad, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(r["bias_grad"], ref.bias.grad, rtol=1e-4, atol=1e-4)
        # the unbiased variance of all 4·5·6 pixels, as nn.BatchNorm2d keeps it
        torch.testing.assert_close(r["running_mean"], ref.running_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(r["running_var"], ref.running_var, rtol=1e-5, atol=1e-6)
        assert r["calls"] == (1, 1), f"all-reduces (forward, backward): {r['calls']}"
