"""Abstract, sharded init of the train state (`init_sharded_state`) and the donated step, on 8 fake CPU devices.

The `paper` shape (7B parameters, ~84 GB of f32 weights and AdamW moments) is only compiled, never run: XLA's
memory analysis gives what each device would hold. The small shape is trained for real through `train_model`.
"""

import os

import jax
import numpy as np
import optax
import pytest
from eight_devices import run_on_8_devices
from flax import nnx

from vipra_jax.models.vq_tokenizer import VQTokenizer
from vipra_jax.train import sharding
from vipra_jax.train.state import abstract_state, init_sharded_state, init_state

PAPER_SCRIPT = r"""
import json, math, jax, numpy as np
from vipra_jax.presets import PRESETS
from vipra_jax.loaders.video_model import build_video_model, video_shape
from vipra_jax.train import sharding
from vipra_jax.train.optim import OptimConfig, build_optimizer
from vipra_jax.train.state import abstract_state, init_state
from flax import nnx
assert len(jax.devices()) == 8, jax.devices()
cfg = PRESETS["paper"]()
shape = video_shape(cfg, 0, 8192, 196, cfg.latent.model.codebook_size, cfg.latent.model.code_grid ** 2)
make = lambda: build_video_model(cfg, shape, 0)
tx = build_optimizer(OptimConfig(lr=1e-4, weight_decay=0.01), nnx.state(nnx.eval_shape(make), nnx.Param))
graphdef, abstract = abstract_state(make, tx, 0)
mesh = sharding.make_mesh(fsdp=8)
state_sh = sharding.tree_shardings(abstract, mesh)
leaves = jax.tree.leaves(abstract)
total = sum(math.prod(x.shape) * x.dtype.itemsize for x in leaves)
params = sum(math.prod(x.shape) for x in jax.tree.leaves(abstract.params))
per_device = sum(math.prod(s.shard_shape(x.shape)) * x.dtype.itemsize
                 for x, s in zip(leaves, jax.tree.leaves(state_sh)))
largest = max(leaves, key=lambda x: math.prod(x.shape))
largest_sh = jax.tree.leaves(state_sh)[leaves.index(largest)]
compiled = jax.jit(lambda: init_state(make(), tx, 0)[1], out_shardings=state_sh).lower().compile()
mem = compiled.memory_analysis()
print(json.dumps({"params": params, "total_bytes": total, "per_device_bytes": per_device,
                  "out_bytes": mem.output_size_in_bytes, "temp_bytes": mem.temp_size_in_bytes,
                  "largest_full": math.prod(largest.shape),
                  "largest_shard": math.prod(largest_sh.shard_shape(largest.shape))}))
"""

TRAIN_SCRIPT = r"""
import json, sys, jax, numpy as np
from flax import nnx
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.config import OptimConfig, RunConfig, TrainRuntime
from vipra_jax.models.batch import TokenBatch
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn
from vipra_jax.train.run import train_model
from vipra_jax.train.state import TrainState
assert len(jax.devices()) == 8, jax.devices()
shape = VideoModelShape(TransformerShape(width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128), "bpe", 64, 8, 32, 16,
                        8, 4, 14)
def batch(k):
    r = np.random.default_rng(k)
    return TokenBatch.from_dict(
        {"text_ids": r.integers(3, 64, (8, 8)).astype(np.int32), "text_valid": np.ones((8, 8), bool),
         "frames": r.integers(0, 32, (8, 2, 16)).astype(np.int32),
         "future": r.integers(0, 32, (8, 16)).astype(np.int32),
         "latents": r.integers(0, 8, (8, 14, 4)).astype(np.int32)})
seen = []
def record(k):
    seen.append(k)
    return batch(k)
run = RunConfig(steps=6, batch_size=8, fsdp=4, log_every=1)
trained, last = train_model(lambda: VideoModel(shape, rngs=nnx.Rngs(0)), OptimConfig(lr=1e-3),
                            make_loss_fn(PretrainWeights()), record, run, TrainRuntime(checkpoint_every=1),
                            __import__("pathlib").Path(sys.argv[1]), seed=0, section="pretrain")
rows = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
q = trained.transformer.layers.q_proj.kernel[...]
print(json.dumps({"losses": [r["loss"] for r in rows], "steps": seen, "host": isinstance(q, np.ndarray) or
                  len(q.sharding.device_set) == 1}))
"""


def test_abstract_state_allocates_nothing_and_the_sharded_build_equals_the_eager_one():
    shape = __import__("stages.tokenizer", fromlist=["x"]).tokenizer_shape(
        __import__("vipra_jax.presets", fromlist=["x"]).PRESETS["tiny"]()
    )
    make = lambda: VQTokenizer(shape, rngs=nnx.Rngs(3))  # noqa: E731
    tx = optax.adamw(1e-3)
    graphdef, abstract = abstract_state(make, tx, 3)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(abstract))
    mesh = sharding.make_mesh()
    _, state, state_sh = init_sharded_state(make, tx, 3, lambda t: sharding.tree_shardings(t, mesh))
    _, eager = init_state(make(), tx, 3)
    got, want = jax.tree.leaves(jax.device_get(state)), jax.tree.leaves(jax.device_get(eager))
    assert [np.shape(x) for x in got] == [x.shape for x in jax.tree.leaves(abstract)]
    assert len(got) == len(want)
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))  # the VQ tokenizer: bitwise
    assert jax.tree.structure(state_sh) == jax.tree.structure(abstract)


@pytest.mark.slow
def test_the_paper_state_is_built_in_shards_never_whole(tmp_path):
    out = run_on_8_devices(tmp_path, PAPER_SCRIPT)
    print(out)
    assert 6e9 < out["params"] < 8e9  # the 7B transformer and its heads
    assert out["total_bytes"] == pytest.approx(12 * out["params"], rel=0.01)  # f32 weights + two AdamW moments
    # each device holds about an eighth (small leaves are replicated) and computes no whole tensor on the way
    assert out["per_device_bytes"] < out["total_bytes"] / 8 * 1.02
    assert out["out_bytes"] == pytest.approx(out["per_device_bytes"], rel=0.01)
    assert out["out_bytes"] + out["temp_bytes"] < out["total_bytes"] / 4
    assert out["largest_shard"] * 8 == out["largest_full"]


@pytest.mark.slow
def test_train_model_builds_sharded_donates_and_resumes_on_8_devices(tmp_path):
    work = tmp_path / "work"
    first = run_on_8_devices(tmp_path, TRAIN_SCRIPT, str(work))
    assert first["steps"] == list(range(6)) and len(first["losses"]) == 6
    assert first["losses"][-1] < first["losses"][0] and first["host"]
    # the finished run again: restored from its last checkpoint (written from donated, sharded states), no step redone
    again = run_on_8_devices(tmp_path, TRAIN_SCRIPT, str(work))
    assert again["steps"] == [] and again["losses"] == first["losses"]


def test_the_8_device_processes_keep_the_suites_xla_flags_and_path(tmp_path, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path / "extra"))
    script = (
        "import json, os, jax; e = os.environ; print(json.dumps([len(jax.devices()), e['XLA_FLAGS'], e['PYTHONPATH']]))"
    )
    n, flags, path = run_on_8_devices(tmp_path, script)
    assert n == 8
    assert flags.split() == [
        "--xla_cpu_enable_concurrency_optimized_scheduler=false",
        "--xla_force_host_platform_device_count=8",
    ]
    assert path.split(os.pathsep) == [os.getcwd(), str(tmp_path / "extra")]
