"""PyTorch eager reference of the learner's critic step and actor step, for timing.

The same math as host-learner/src/learner/{rule,update,nets,backend/adam}.rs at the S1 sizes
(z 256, s 64, 20 trainable of 31 action dims, n = 6, N = 10 critics, M = 2, batch 256,
3 x 512 LayerNorm MLPs), written the fastest way plain eager PyTorch allows: each
ensemble layer is one baddbmm, the target path runs under torch.no_grad, the critics'
weights take no gradient in the actor step, Adam is the fused CPU kernel, and the
process uses a fixed number of intra-op threads.

It also measures the machine's sgemm rate (one large square matmul), the rate of the
products the steps are made of as the learner runs them (one intra-op thread each,
`--threads` at once), and counts each step's matmul FLOPs from the shapes, and prints one
JSON object on stdout:
    python3 learner_ref.py [--threads 2] [--warmup 5] [--iters 20]
"""

import argparse
import json
import math
import statistics
import time

import torch
import torch.nn.functional as F

# S1 sizes (protocol::messages and learner::config defaults).
Z, S, N_BUDGET, A = 256, 64, 6, 20
SPAN = 2 * N_BUDGET
BATCH, WIDTH, LAYERS = 256, 512, 3
CRITICS, SUBSET = 10, 2
GAMMA, LR = 0.99, 3e-4
BOUND = 0.05
NOISE_STD, NOISE_CLIP = 0.2 * BOUND, 0.5 * BOUND
W_BC, W_SMOOTH, W_K = 10.0, 1.0, (0.1, 1.0, 1.0)
LN_EPS = 1e-5
ACTOR_IN = Z + S + SPAN * A
ACTOR_OUT = SPAN * A
CRITIC_IN = Z + S + SPAN * A


class EnsembleMlp(torch.nn.Module):
    """`members` MLPs with weights [N, in, out]: LayerNorm (per-member gain and shift)
    and ReLU after every hidden layer, as nets.rs."""

    def __init__(self, members, inp, out, out_scale, gen):
        super().__init__()
        self.members = members
        dims = [inp] + [WIDTH] * LAYERS
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        self.gains = torch.nn.ParameterList()
        self.shifts = torch.nn.ParameterList()
        for fan_in, fan_out in zip(dims, dims[1:] + [out]):
            scale = out_scale if fan_out == out else 1.0
            bound = scale / math.sqrt(fan_in)
            self.weights.append(uniform([members, fan_in, fan_out], bound, gen))
            self.biases.append(uniform([members, 1, fan_out], bound, gen))
        for _ in range(LAYERS):
            self.gains.append(torch.nn.Parameter(torch.ones(members, 1, WIDTH)))
            self.shifts.append(torch.nn.Parameter(torch.zeros(members, 1, WIDTH)))

    def layers(self, members=None):
        """(weight, bias, gain, shift) per layer; gathered rows when `members` is given."""
        pick = (lambda t: t) if members is None else (lambda t: t.index_select(0, members))
        hidden = [
            tuple(pick(t) for t in group)
            for group in zip(self.weights[:-1], self.biases[:-1], self.gains, self.shifts)
        ]
        return hidden, (pick(self.weights[-1]), pick(self.biases[-1]))

    def forward(self, x, members=None):
        hidden, (w_out, b_out) = self.layers(members)
        count = self.members if members is None else members.numel()
        h = x.unsqueeze(0).expand(count, -1, -1)
        for w, b, gain, shift in hidden:
            h = torch.baddbmm(b, h, w)
            h = torch.addcmul(shift, F.layer_norm(h, (WIDTH,), eps=LN_EPS), gain).relu_()
        return torch.baddbmm(b_out, h, w_out)


def uniform(dims, bound, gen):
    return torch.nn.Parameter(torch.empty(dims).uniform_(-bound, bound, generator=gen))


class Actor(torch.nn.Module):
    """a = ā + bound · tanh(f(z, s, ā)) on the trainable dims of [0, 2n)."""

    def __init__(self, gen):
        super().__init__()
        self.mlp = EnsembleMlp(1, ACTOR_IN, ACTOR_OUT, 1e-3, gen)

    def forward(self, z, s, reference):
        b = reference.shape[0]
        x = torch.cat([z, s, reference.reshape(b, -1)], 1)
        residual = self.mlp(x).squeeze(0).tanh() * BOUND
        return reference + residual.reshape(b, SPAN, A)


def critic_input(z, s, committed, executed):
    b = z.shape[0]
    return torch.cat([z, s, committed.reshape(b, -1), executed.reshape(b, -1)], 1)


def sq_norm(x):
    """Squared norm over every dim but the first, averaged over the first."""
    return x.square().sum() / x.shape[0]


def smoothness(seq):
    total = seq.new_zeros(())
    diff = seq
    for w in W_K:
        if diff.shape[1] < 2:
            break
        diff = diff[:, 1:] - diff[:, :-1]
        total = total + sq_norm(diff) * w
    return total


class Learner:
    def __init__(self, seed=0):
        gen = torch.Generator().manual_seed(seed)
        self.actor = Actor(gen)
        self.actor_target = Actor(gen)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics = EnsembleMlp(CRITICS, CRITIC_IN, 1, 1.0, gen)
        self.critic_targets = EnsembleMlp(CRITICS, CRITIC_IN, 1, 1.0, gen)
        self.critic_targets.load_state_dict(self.critics.state_dict())
        for p in [*self.actor_target.parameters(), *self.critic_targets.parameters()]:
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=LR, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=LR, fused=True)
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.span_discount = GAMMA ** SPAN

    def critic_step(self, b):
        with torch.no_grad():
            subset = torch.randperm(CRITICS, generator=self.gen)[:SUBSET].sort().values
            noise = (torch.randn(b["next_reference"].shape, generator=self.gen) * NOISE_STD).clamp_(
                -NOISE_CLIP, NOISE_CLIP
            )
            ref = b["next_reference"]
            chunk = self.actor_target(b["next_z"], b["next_state"], ref)
            smoothed = torch.minimum(torch.maximum(chunk + noise, ref - BOUND), ref + BOUND)
            x = critic_input(b["next_z"], b["next_state"], b["next_committed"], smoothed[:, N_BUDGET:])
            q_next = self.critic_targets(x, subset).amin(0)
            y = b["reward"] + (1.0 - b["done"]) * q_next * self.span_discount
        self.critic_opt.zero_grad()
        q = self.critics(critic_input(b["z"], b["state"], b["committed"], b["executed"]))
        loss = (q - y).square().mean(1).sum()
        loss.backward()
        self.critic_opt.step()
        return loss.detach()

    def actor_step(self, b):
        for p in self.critics.parameters():
            p.requires_grad_(False)
        self.actor_opt.zero_grad()
        chunk = self.actor(b["z"], b["state"], b["reference"])
        committed = b["committed"]
        executed = chunk[:, N_BUDGET:]
        q = self.critics(critic_input(b["z"], b["state"], committed, executed)).mean()
        bc = sq_norm(chunk - b["target"])
        smooth = smoothness(torch.cat([committed, executed], 1))
        loss = -q + bc * W_BC + smooth * W_SMOOTH
        loss.backward()
        self.actor_opt.step()
        for p in self.critics.parameters():
            p.requires_grad_(True)
        return loss.detach()


def synthetic_batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    n = lambda *d, scale=1.0: torch.randn(d, generator=g) * scale
    reference = n(BATCH, SPAN, A, scale=0.3)
    next_reference = n(BATCH, SPAN, A, scale=0.3)
    coin = n(BATCH, 1)
    return {
        "z": n(BATCH, Z),
        "state": n(BATCH, S),
        "reference": reference,
        "committed": reference[:, :N_BUDGET] + n(BATCH, N_BUDGET, A, scale=0.01),
        "executed": reference[:, N_BUDGET:] + n(BATCH, N_BUDGET, A, scale=0.01),
        "target": reference.clone(),
        "next_z": n(BATCH, Z),
        "next_state": n(BATCH, S),
        "next_reference": next_reference,
        "next_committed": next_reference[:, :N_BUDGET].clone(),
        "reward": (coin > 0).float(),
        "done": (coin > 1.28).float(),
    }


def mlp_flops(batch, members, inp, out):
    """Forward matmul FLOPs of `members` MLPs, and the backward FLOPs of the weight
    gradients and of the hidden layers' input gradients (every layer but the first)."""
    dims = [inp] + [WIDTH] * LAYERS + [out]
    layers = [2 * batch * members * i * o for i, o in zip(dims, dims[1:])]
    forward = sum(layers)
    return forward, forward, sum(layers[1:])


def step_flops():
    """Matmul FLOPs each step needs, from the shapes: forward, the weight gradients of the
    nets being trained, and the input gradients the chain rule needs (none into the
    first layer of a net whose input carries no gradient; into the critics' first layer
    only for the a[n,2n) columns in the actor step)."""
    actor_f, actor_w, actor_x = mlp_flops(BATCH, 1, ACTOR_IN, ACTOR_OUT)
    target_critic_f, _, _ = mlp_flops(BATCH, SUBSET, CRITIC_IN, 1)
    critic_f, critic_w, critic_x = mlp_flops(BATCH, CRITICS, CRITIC_IN, 1)
    critic = actor_f + target_critic_f + critic_f + critic_w + critic_x
    first_layer_executed = 2 * BATCH * CRITICS * WIDTH * N_BUDGET * A
    actor = actor_f + actor_w + actor_x + critic_f + critic_x + first_layer_executed
    return {"critic_step": critic, "actor_step": actor}


def sgemm_rate(size=2048, reps=20):
    """GFLOP/s of a large square float32 matmul, the best of `reps` (on a shared machine
    the best run is the one least disturbed)."""
    a = torch.randn(size, size)
    b = torch.randn(size, size)
    out = torch.empty(size, size)
    torch.mm(a, b, out=out)
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 / best / 1e9


def layer_product_rate(threads, reps=20, inner=10):
    """GFLOP/s of one thread's products of the steps' hidden-layer shape (batch 256, width
    512: the forward, the weight gradient and the input gradient orientations), with
    `threads` threads at once, each at one intra-op thread, as the learner runs its critics
    member by member: the best of `reps`. No fp32 step built on these products can run
    faster than its FLOPs at `threads` times this rate."""
    import threading

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    operands = [
        (torch.randn(BATCH, WIDTH), torch.randn(WIDTH, WIDTH), torch.randn(BATCH, WIDTH))
        for _ in range(threads)
    ]
    start = threading.Barrier(threads + 1)
    done = threading.Barrier(threads + 1)
    stop = [False]

    def work(x, w, g):
        torch.set_num_threads(1)
        out, w_grad, x_grad = torch.empty(BATCH, WIDTH), torch.empty(WIDTH, WIDTH), torch.empty(BATCH, WIDTH)
        while True:
            start.wait()
            if stop[0]:
                return
            for _ in range(inner):
                torch.mm(x, w, out=out)
                torch.mm(x.t(), g, out=w_grad)
                torch.mm(g, w.t(), out=x_grad)
            done.wait()

    workers = [threading.Thread(target=work, args=ops) for ops in operands]
    for worker in workers:
        worker.start()
    best = math.inf
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        start.wait()
        done.wait()
        best = min(best, time.perf_counter() - t0)
    stop[0] = True
    start.wait()
    for worker in workers:
        worker.join()
    torch.set_num_threads(previous)
    flops = inner * 3 * 2 * BATCH * WIDTH * WIDTH
    return flops / best / 1e9


def time_step(step, batch, warmup, iters):
    for _ in range(warmup):
        step(batch)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        step(batch)
        times.append(time.perf_counter() - t0)
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--iters", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    learner = Learner()
    batch = synthetic_batch()
    out = {
        "side": "reference",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "sgemm_gflops": sgemm_rate(),
        "layer_gflops_per_thread": layer_product_rate(args.threads),
        "flops": step_flops(),
        "critic_step": time_step(learner.critic_step, batch, args.warmup, args.iters),
        "actor_step": time_step(learner.actor_step, batch, args.warmup, args.iters),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
