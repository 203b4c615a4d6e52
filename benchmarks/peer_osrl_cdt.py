"""Time OSRL's own CDT training step; run inside the peer venv (`benchmarks/.peer-osrl-venv`).

Usage: `python peer_osrl_cdt.py --batch 64 --context 20 --steps 30 --warmup 3 --threads 2
--state-dim 8 --act-dim 2`. Prints one JSON line (the last line of stdout) with the seconds of
each timed step and the versions used.

The model and trainer are OSRL's (`osrl.algorithms.CDT`, `CDTTrainer`), built the way OSRL's
CDT training script builds them: reward and cost tokens on, learned timestep embedding,
stochastic Gaussian action head (init temperature 0.1, target entropy -act_dim), dropout 0.1 on
attention, residuals and embeddings, AdamW lr 1e-4 / weight decay 1e-4, warmup 500, gradient
clip 0.25, cost classifier weight 0.02. A timed step is what OSRL's loop does per step: move
one batch to the device, then `CDTTrainer.train_one_step(...)` (forward, losses, backward,
clipping, optimizer steps, temperature step, scheduler step, the `.item()` logging calls into
the default `DummyLogger`).

The peer has no access to geodt's data, so it is fed random tensors of the right shapes and
dtypes, made before timing starts: OSRL's figure therefore EXCLUDES data loading (its
`SequenceDataset` + DataLoader), which favours OSRL. Nothing from geodt is imported here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--context", type=int, default=20)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--state-dim", type=int, default=8)
    parser.add_argument("--act-dim", type=int, default=2)
    parser.add_argument("--embed-dim", type=int, default=128)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--episode-len", type=int, default=1000)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def random_batches(torch, n: int, args: argparse.Namespace) -> list[tuple]:
    """`n` batches shaped like OSRL's SequenceDataset output, in train_one_step's order:
    states, actions, returns, costs_return, time_steps, mask, episode_cost, costs."""
    gen = torch.Generator().manual_seed(args.seed)
    B, K = args.batch, args.context
    batches = []
    for _ in range(n):
        states = torch.randn(B, K, args.state_dim, generator=gen)
        actions = torch.rand(B, K, args.act_dim, generator=gen) * 2 - 1
        returns = torch.rand(B, K, generator=gen) * 10
        costs_return = torch.rand(B, K, generator=gen) * 50
        start = torch.randint(0, args.episode_len - K, (B, 1), generator=gen)
        time_steps = start + torch.arange(K)[None]
        # Right padding on ~10% of the samples (OSRL pads the tail of short segments).
        lengths = torch.where(torch.rand(B, generator=gen) < 0.1,
                              torch.randint(1, K + 1, (B,), generator=gen), torch.full((B,), K))
        mask = (torch.arange(K)[None] < lengths[:, None]).float()
        episode_cost = torch.rand(B, generator=gen) * 50
        costs = (torch.rand(B, K, generator=gen) < 0.1).float()
        batches.append((states, actions, returns, costs_return, time_steps, mask, episode_cost,
                        costs))
    return batches


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    from importlib.metadata import version

    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    from osrl.algorithms import CDT, CDTTrainer

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    model = CDT(
        state_dim=args.state_dim, action_dim=args.act_dim, max_action=1.0,
        seq_len=args.context, episode_len=args.episode_len, embedding_dim=args.embed_dim,
        num_layers=args.layers, num_heads=args.heads, attention_dropout=0.1,
        residual_dropout=0.1, embedding_dropout=0.1, time_emb=True, use_rew=True,
        use_cost=True, cost_transform=True, add_cost_feat=False, mul_cost_feat=False,
        cat_cost_feat=False, action_head_layers=1, cost_prefix=False, stochastic=True,
        init_temperature=0.1, target_entropy=-args.act_dim,
    ).to(device)
    trainer = CDTTrainer(
        model, env=None, learning_rate=1e-4, weight_decay=1e-4, betas=(0.9, 0.999),
        clip_grad=0.25, lr_warmup_steps=500, reward_scale=0.1, cost_scale=1.0,
        loss_cost_weight=0.02, loss_state_weight=0.0, cost_reverse=False, no_entropy=False,
        device=device,
    )
    model.train()
    batches = random_batches(torch, args.warmup + args.steps, args)

    def step(batch: tuple) -> None:
        trainer.train_one_step(*[b.to(device) for b in batch])

    for batch in batches[: args.warmup]:
        step(batch)
    times = []
    for batch in batches[args.warmup:]:
        start = time.perf_counter()
        step(batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    print(json.dumps({
        "times": times, "batch": args.batch, "context": args.context, "device": device,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "osrl": version("osrl-lib"), "fsrl": version("fast-safe-rl"),
        "parameters": sum(p.numel() for p in model.parameters()),
    }))


if __name__ == "__main__":
    main(sys.argv[1:])
