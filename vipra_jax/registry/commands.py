"""The `vipra` command's subcommands that are not stages: every evaluation or analysis with its own command line
(`python -m evals.<name>`) and every benchmark script (`python benchmarks/<name>.py`), as (name, one line).

The stages' subcommands come from the stage registry (`stages.py`: one per stage module); `stages/cli.py` reads
both, and tests/test_vipra_cli.py checks that every `evals` module with a `main` and every benchmark script with a
`__main__` block is listed here. Data only (docs/architecture.md).
"""

from __future__ import annotations

EVALS: tuple[tuple[str, str], ...] = (
    ("expert_montage", "film the scripted expert on each Bridge task (mp4 montage + PNG filmstrip)"),
    ("lam_controlled", "controlled latent-action benchmark: does a LAM's code carry the motion"),
    ("lam_videos", "the LAM's decoder on real robot videos against copying frame t"),
    ("latent_analysis", "analyses of a trained latent action model (code usage, probes)"),
    ("policy_offline", "offline diagnostics of a finetuned policy on its demos"),
    ("replay_demos", "replay the demos' recorded actions through the closed-loop evaluation"),
    ("report_html", "a report or ablations artifact as one self-contained HTML page"),
    ("text_probe", "paraphrase robustness of pretrained models with MiniLM vs BPE text"),
)

BENCHMARKS: tuple[tuple[str, str], ...] = (
    ("attention_kernels", "XLA vs cuDNN attention in the policy's sampling"),
    ("augment_motion", "how much of the frame pair's difference is motion under finetune augmentation"),
    ("augment_tokens", "how many of a frame's image tokens finetune augmentation changes, against the motion"),
    ("carry_parts", "a file over a device call's 64 MiB carried in verified parts (split, stash, join)"),
    ("collect_repro", "does data collection repeat: two collects' videos and demos compared file by file"),
    ("controller_choice", "the Bridge controller's choices on the scripted expert"),
    ("eval_throughput", "closed-loop evaluation episodes per second"),
    ("expert_fingerprint", "the scripted expert's success and trajectories, fingerprinted"),
    ("gpu_run", "a GPU plan (benchmarks/gpu_plans/*.json): its commands in order, logged"),
    ("lam_train", "LAM training step time"),
    ("paired_gaps", "paired differences of evaluations over the same layouts, from their episodes files"),
    ("lease_results", "a GPU lease's packs into benchmarks/results/: kept files and one closed-loop row per eval"),
    ("native_consistency", "native MuJoCo vs MJX on the same episodes"),
    ("policy_latency", "policy inference latency per chunk"),
    ("ppo_reach", "PPO on a reach task in the Bridge env (a physics sanity check)"),
    ("pretrain_mfu", "pretraining step time and MFU"),
    ("report_json", "a store's results as one JSON"),
    ("serve_latency", "round-trip latency through the policy server"),
    ("sim_throughput", "physics steps per second, MJX and native"),
)
