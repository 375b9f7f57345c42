"""Analyses of a trained latent action model (paper, Appendix "Latent Action Learning").

    python -m evals.latent_analysis [--latent ID] [--demos ID] [--compare ID] [--out DIR]

Writes into DIR (default `reports/latent/<latent id>/`):
  code_usage.png       code usage (token position x code) split by the motion the sim's ground truth records in
                       the demos: the expert's commanded dz (up/down) and dy (left/right) at that step
  transfer.png         latent transfer: the codes of clip A decoded, autoregressively, from clip B's first frame
  probe.json / .png    a ridge-regression probe from frozen latents of transition t -> t+1 to the demo's action t,
                       test MSE (z-scored actions; 1.0 = predicting the mean) on held-out episodes, ridge weight
                       chosen on validation episodes, against the same probe on a random-init LAM
                       (and, with --compare, on a second LAM, e.g. trained with --latent.flow_weight 0)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from vipra_jax.artifacts import ArtifactError, Store  # noqa: E402
from vipra_jax.data import episode_paths, read_episodes  # noqa: E402
from vipra_jax.loaders.lam import load_lam  # noqa: E402
from vipra_jax.models.lam import LatentActionModel  # noqa: E402
from vipra_jax.store_env import add_store_arg, command_prog, store_from_arg  # noqa: E402

DIRECTIONS = {"up": (2, 1), "down": (2, -1), "left": (1, 1), "right": (1, -1)}  # (action dim, sign); +y is left
MOTION_THRESHOLD = 0.005  # m per step: smaller commanded motions count as still


@jax.jit
def _encode_pairs(model: LatentActionModel, pairs: jax.Array) -> tuple[jax.Array, jax.Array]:
    # One compiled program for every episode and every model of the same shape (the trained LAM, its random-init
    # twin): a jit made per call traced and compiled again for each of the demos (minutes on a GPU).
    return model.encode(pairs), model.infer_codes(pairs)


def transition_latents(model: LatentActionModel, frames: np.ndarray, batch: int = 32):
    """(continuous latents [T-1, C*Q], hard codes [T-1, C]) of every transition t -> t+1 of one episode."""
    pairs = np.stack([frames[:-1], frames[1:]], axis=1)  # [T-1, 2, H, W, 3]
    zs, ids = [], []
    for s in range(0, len(pairs), batch):
        chunk = pairs[s : s + batch]
        pad = np.concatenate([chunk, np.repeat(chunk[-1:], batch - len(chunk), 0)])
        z, i = _encode_pairs(model, jnp.asarray(pad, jnp.float32) / 255)
        zs.append(np.asarray(z)[: len(chunk), 0].reshape(len(chunk), -1))
        ids.append(np.asarray(i)[: len(chunk), 0])
    return np.concatenate(zs), np.concatenate(ids)


def code_usage_by_direction(codes: list[np.ndarray], actions: list[np.ndarray], k: int) -> dict[str, np.ndarray]:
    """{direction: [C, K] counts} over demo steps whose commanded motion goes that way."""
    c = codes[0].shape[1]
    out = {}
    for name, (dim, sign) in DIRECTIONS.items():
        counts = np.zeros((c, k), np.int64)
        for ids, act in zip(codes, actions, strict=True):
            sel = sign * act[: len(ids), dim] > MOTION_THRESHOLD
            for pos in range(c):
                counts[pos] += np.bincount(ids[sel, pos], minlength=k)
        out[name] = counts
    return out


def plot_usage(usage: dict[str, np.ndarray], path: Path) -> None:
    fig, axes = plt.subplots(1, len(usage), figsize=(3.2 * len(usage), 3), constrained_layout=True)
    for ax, (name, counts) in zip(axes, usage.items(), strict=True):
        freq = counts / np.maximum(counts.sum(1, keepdims=True), 1)
        im = ax.imshow(freq, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_title(f"{name} ({counts[0].sum()} steps)")
        ax.set_xlabel("code")
        ax.set_ylabel("token position")
    fig.colorbar(im, ax=axes, shrink=0.8, label="frequency")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def transfer_rollout(model: LatentActionModel, clip_a: np.ndarray, clip_b: np.ndarray) -> np.ndarray:
    """Frames decoded from clip B's first frame with clip A's codes, one step at a time (uint8 [T, H, W, 3])."""
    a = jnp.asarray(clip_a, jnp.float32)[None] / 255
    codes = model.codes_to_vectors(model.infer_codes(a))  # [1, T-1, C, Q]
    frames = [jnp.asarray(clip_b[0], jnp.float32) / 255]
    decode = jax.jit(lambda m, ctx, c: m.decode(ctx, c))
    for k in range(codes.shape[1]):
        ctx = jnp.stack(frames)[None]  # frames 0..k, predicted after the first
        pred = decode(model, ctx, codes[:, : k + 1])[0, -1]
        frames.append(jnp.clip(pred, 0, 1))
    return (np.asarray(jnp.stack(frames)) * 255).round().astype(np.uint8)


def plot_transfer(clip_a, clip_b, rollout, path: Path) -> None:
    rows = [("clip A (codes from)", clip_a), ("clip B (truth)", clip_b), ("A's codes on B", rollout)]
    t = len(clip_a)
    fig, axes = plt.subplots(3, t, figsize=(1.3 * t, 4.2), squeeze=False)
    for r, (name, frames) in enumerate(rows):
        for i in range(t):
            axes[r, i].imshow(frames[i])
            axes[r, i].set_xticks([])
            axes[r, i].set_yticks([])
        axes[r, 0].set_ylabel(name, fontsize=7)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


L2_GRID = (0.1, 1.0, 10.0, 100.0, 1_000.0, 10_000.0)


def ridge_probe(x_train, y_train, x_test, y_test, l2: float = 1.0) -> float:
    """Test MSE of a ridge regression from features to targets (both standardised on the training split).

    Target dimensions constant in training (the expert never rolls or pitches) are left out; 1.0 is what
    predicting the training mean scores.
    """
    keep = y_train.std(0) > 1e-8
    y_train, y_test = y_train[:, keep], y_test[:, keep]
    mx, sx = x_train.mean(0), x_train.std(0) + 1e-6
    my, sy = y_train.mean(0), y_train.std(0)
    xt, yt = (x_train - mx) / sx, (y_train - my) / sy
    xt = np.concatenate([xt, np.ones((len(xt), 1))], 1)
    w = np.linalg.solve(xt.T @ xt + l2 * np.eye(xt.shape[1]), xt.T @ yt)
    xe = np.concatenate([(x_test - mx) / sx, np.ones((len(x_test), 1))], 1)
    return float((((xe @ w) - (y_test - my) / sy) ** 2).mean())


def code_features(ids: np.ndarray, k: int) -> np.ndarray:
    """[N, C * K] one-hot of each transition's hard codes [N, C] (one block per token position): a ridge probe on
    these predicts the action from the codes alone, what pretraining's latent targets can carry."""
    return np.eye(k, dtype=np.float64)[ids].reshape(len(ids), -1)


def selected_ridge_probe(x_train, y_train, x_test, y_test, val_fraction: float = 0.25) -> dict:
    """`ridge_probe` with its weight chosen on the last `val_fraction` of the training rows, then refit on all the
    training rows; the test rows (other episodes) never choose anything."""
    n_val = max(1, int(round(val_fraction * len(x_train))))
    fit, held = slice(None, -n_val), slice(-n_val, None)
    val = {l2: ridge_probe(x_train[fit], y_train[fit], x_train[held], y_train[held], l2) for l2 in L2_GRID}
    best = min(val, key=val.get)
    return {"test_mse": ridge_probe(x_train, y_train, x_test, y_test, best), "l2": best}


def probe_mse(model: LatentActionModel, demos, test_fraction: float = 0.25, feats: list | None = None) -> dict:
    """Ridge probe on whole held-out episodes; the ridge weight is chosen on the last training episodes.

    `feats`: the demos' transition latents under `model`, if already computed.
    """
    feats = feats if feats is not None else [transition_latents(model, ep.frames)[0] for ep in demos]
    acts = [ep.actions[: len(z)] for ep, z in zip(demos, feats, strict=True)]
    n_test = max(1, int(round(test_fraction * len(demos))))
    n_val = max(1, int(round(test_fraction * (len(demos) - n_test))))
    cat = lambda xs: np.concatenate(xs).astype(np.float64)  # noqa: E731
    train_f, train_a = feats[:-n_test], acts[:-n_test]
    val = {
        l2: ridge_probe(cat(train_f[:-n_val]), cat(train_a[:-n_val]), cat(train_f[-n_val:]), cat(train_a[-n_val:]), l2)
        for l2 in L2_GRID
    }
    best = min(val, key=val.get)
    test = ridge_probe(cat(train_f), cat(train_a), cat(feats[-n_test:]), cat(acts[-n_test:]), best)
    return {"test_mse": test, "l2": best}


def analyse(store: Store, latent_id: str | None, demos_id: str | None, compare: str | None, out: Path | None):
    latent = store.find(f"latent/{latent_id}") if latent_id else store.latest("latent")
    demos_art = store.find(f"demos/{demos_id}") if demos_id else store.latest("demos")
    out = out or Path("reports") / "latent" / latent.id
    out.mkdir(parents=True, exist_ok=True)
    model = load_lam(latent)
    demos = read_episodes(episode_paths(demos_art.path / "episodes"))
    latents = [transition_latents(model, ep.frames) for ep in demos]
    codes = [ids for _, ids in latents]
    usage = code_usage_by_direction(codes, [ep.actions for ep in demos], model.shape.codebook_size)
    plot_usage(usage, out / "code_usage.png")
    videos = read_episodes(episode_paths(store.find(f"videos/{latent.inputs['videos']}").path / "episodes")[:2])
    t = min(8, videos[0].num_steps, videos[-1].num_steps)
    clip_a, clip_b = videos[0].frames[:t], videos[-1].frames[:t]
    plot_transfer(clip_a, clip_b, transfer_rollout(model, clip_a, clip_b), out / "transfer.png")
    if len(demos) < 3:
        raise ValueError(f"demos/{demos_art.id}: the probe needs at least 3 episodes (train, val, test)")
    probes = {latent.id: probe_mse(model, demos, feats=[z for z, _ in latents])}
    probes["random_init"] = probe_mse(LatentActionModel(model.shape, rngs=nnx.Rngs(12345)), demos)
    if compare:
        other = store.find(f"latent/{compare}")
        probes[other.id] = probe_mse(load_lam(other), demos)
    rows = {k: v["test_mse"] for k, v in probes.items()}
    result = {
        "latent": latent.id,
        "demos": demos_art.id,
        "probe_test_mse": rows,
        "probe_l2": {k: v["l2"] for k, v in probes.items()},
        "usage_by_direction": {k: v.tolist() for k, v in usage.items()},
    }
    (out / "probe.json").write_text(json.dumps(result, indent=1))
    fig, ax = plt.subplots(figsize=(4, 3), constrained_layout=True)
    ax.bar(list(rows), list(rows.values()))
    ax.set_ylabel("probe test MSE (z-scored actions)")
    ax.tick_params(axis="x", labelsize=7)
    fig.savefig(out / "probe.png", dpi=100)
    plt.close(fig)
    return result, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog=command_prog("python -m evals.latent_analysis"), description=__doc__.split("\n")[0]
    )
    add_store_arg(ap)
    ap.add_argument("--latent", default=None, help="latent artifact id (default: the latest)")
    ap.add_argument("--demos", default=None, help="demos artifact id (default: the latest)")
    ap.add_argument("--compare", default=None, help="a second latent artifact for the probe (e.g. no flow loss)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    try:  # an empty --store or $VIPRA_ARTIFACTS, a missing or damaged store: one line
        store = store_from_arg(args.store)
        result, out = analyse(store, args.latent, args.demos, args.compare, args.out)
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result["probe_test_mse"]))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
