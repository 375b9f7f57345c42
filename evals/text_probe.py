"""Which text encoder to condition on: paraphrase robustness of pretrained models with MiniLM vs BPE text.

For each given `pretrain` artifact, on its held-out episodes, the validation CE of the latent-action and
future-frame tokens is measured with the episode's own instruction, with unseen paraphrases of it, and with
another task's instruction. A model that uses its text should get worse with the wrong instruction; a robust one
should not get worse with a paraphrase. Also measured: paraphrase retrieval, i.e. whether the model's text
representation (its hidden states over the text segment, mean-pooled) of a paraphrase is nearest to that of the
right training instruction.

    python -m evals.text_probe --pretrain ID [ID ...] [--store artifacts] [--out reports/text_probe.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vipra_jax import config as C
from vipra_jax.artifacts import ArtifactError, Store
from vipra_jax.data.episode import holdout_split
from vipra_jax.data.token_corpus import load_token_corpus
from vipra_jax.data.token_windows import TokenWindows
from vipra_jax.loaders.video_model import load_pretrained
from vipra_jax.models.batch import Text
from vipra_jax.models.text import text_rows
from vipra_jax.registry.tasks import TASKS as TASK_REGISTRY
from vipra_jax.store_env import add_store_arg, store_from_arg
from vipra_jax.train.pretrain_objective import pretrain_losses

# Held-out wordings (never seen in training) of each task's instruction: the task registry's `paraphrases`.
PARAPHRASES = {t.instruction: list(t.paraphrases) for t in TASK_REGISTRY}
TASKS = list(PARAPHRASES)


def _text(cfg, texts: list[str], bpe) -> Text:
    return text_rows(cfg.pretrain.model.text_encoder, cfg.pretrain.model.text_len, texts, bpe)


def _windows_with(base: TokenWindows, texts: list[str], episode_text: list[str], cfg, bpe) -> TokenWindows:
    """The same windows, each episode's instruction replaced by `episode_text[e]` (rows from `texts`)."""
    rows = np.array([texts.index(s) for s in episode_text], np.int32)
    return TokenWindows(base.tokens, base.labels, rows, base.horizon, _text(cfg, texts, bpe))


def _mean_terms(model, windows: TokenWindows, ids: np.ndarray, batch: int) -> dict[str, float]:
    fn = jax.jit(pretrain_losses)
    out: dict[str, list[float]] = {}
    for s in range(0, len(ids) - len(ids) % batch, batch):
        for k, v in jax.device_get(fn(model, windows.gather(ids[s : s + batch]))).items():
            out.setdefault(k, []).append(float(v))
    return {k: float(np.mean(v)) for k, v in out.items() if k in ("ce/latents", "ce/future")}


def text_representation(model, text: Text) -> np.ndarray:
    """Mean-pooled hidden states of the decoder over the text segment alone (causal: text sees only text)."""
    x = model.embed_text(jax.tree.map(jnp.asarray, text))
    b, t, _ = x.shape
    h, _ = model.transformer(x, jnp.broadcast_to(jnp.arange(t), (b, t)))
    m = np.asarray(text.valid)[..., None].astype(np.float32)
    e = (np.asarray(h, np.float32) * m).sum(1) / m.sum(1)
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def probe(store: Store, pretrain_id: str, windows_per_case: int = 256) -> dict:
    art = store.find(f"pretrain/{pretrain_id}")
    saved = art.manifest["config"]
    cfg = C.from_dict({sec: saved[sec] for sec in ("data", "pretrain")})  # the config the model was pretrained with
    roles = ("videos", "labels", "image_tokens")  # what load_token_corpus reads; each role is its stage's name
    inputs = {r: store.find(f"{r}/{art.manifest['inputs'][r]}") for r in roles}
    model, bpe = load_pretrained(art)
    names, tokens, labels, instructions, _, _ = load_token_corpus(inputs)
    _, held = holdout_split(len(names), cfg.pretrain.holdout_every)
    held = [i for i in held if instructions[i] in PARAPHRASES] or [
        i for i in range(len(names)) if instructions[i] in PARAPHRASES
    ]
    own = [instructions[i] for i in held]
    texts = sorted({*TASKS, *(p for ps in PARAPHRASES.values() for p in ps)})
    base = TokenWindows(
        [tokens[i] for i in held],
        [labels[i] for i in held],
        np.zeros(len(held), np.int32),
        cfg.data.horizon,
        _text(cfg, texts, bpe),
    )
    ids = np.random.default_rng(0).permutation(len(base))[:windows_per_case]
    b = cfg.pretrain.run.batch_size
    cases = {"own": _mean_terms(model, _windows_with(base, texts, own, cfg, bpe), ids, b)}
    n_para = min(len(v) for v in PARAPHRASES.values())  # every task's first n_para wordings
    for k in range(n_para):
        cases[f"paraphrase_{k}"] = _mean_terms(
            model, _windows_with(base, texts, [PARAPHRASES[s][k] for s in own], cfg, bpe), ids, b
        )
    wrong = [TASKS[(TASKS.index(s) + 1) % len(TASKS)] for s in own]
    cases["wrong_task"] = _mean_terms(model, _windows_with(base, texts, wrong, cfg, bpe), ids, b)
    para = {k: float(np.mean([cases[f"paraphrase_{i}"][k] for i in range(n_para)])) for k in cases["own"]}
    # retrieval: is each paraphrase's text representation nearest its own instruction's?
    rep = text_representation(model, _text(cfg, texts, bpe))
    task_rep = rep[[texts.index(t) for t in TASKS]]
    hits = [int(np.argmax(task_rep @ rep[texts.index(p)]) == i) for i, t in enumerate(TASKS) for p in PARAPHRASES[t]]
    return {
        "pretrain": pretrain_id,
        "text_encoder": cfg.pretrain.model.text_encoder,
        "held_out_episodes": len(held),
        "windows": int(len(ids) - len(ids) % b),
        "ce": cases,
        "wrong_minus_own": {k: cases["wrong_task"][k] - cases["own"][k] for k in para},
        "paraphrase_minus_own": {k: para[k] - cases["own"][k] for k in para},
        "paraphrase_retrieval": float(np.mean(hits)),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pretrain", nargs="+", required=True, help="pretrain artifact ids (e.g. one per text encoder)")
    add_store_arg(ap)
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--out", default="reports/text_probe.json")
    args = ap.parse_args(argv)
    try:  # an empty --store or $VIPRA_ARTIFACTS, a missing or damaged store: one line
        store = store_from_arg(args.store)
        results = [probe(store, pid, args.windows) for pid in args.pretrain]
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    for r in results:
        print(
            json.dumps(
                {k: r[k] for k in ("text_encoder", "wrong_minus_own", "paraphrase_minus_own", "paraphrase_retrieval")}
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
