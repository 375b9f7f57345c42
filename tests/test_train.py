import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from eight_devices import run_on_8_devices
from flax import nnx
from lam_helpers import batch_fn, moving_squares, params_close, setup

from vipra_jax.train.checkpoint import Checkpointer
from vipra_jax.train.log import MetricLogger
from vipra_jax.train.loop import fit
from vipra_jax.train.optim import OptimConfig, build_optimizer, decays, lr_multiplier


class _Two(nnx.Module):
    def __init__(self):
        self.enc = nnx.Linear(2, 2, rngs=nnx.Rngs(0))
        self.norm = nnx.LayerNorm(2, rngs=nnx.Rngs(0))
        self.head = nnx.Linear(2, 2, rngs=nnx.Rngs(1))
        self.codebook = nnx.Param(jnp.ones((4, 2)))


def test_optimizer_decays_only_weights_and_scales_prefixed_modules():
    assert decays("enc/kernel") and not decays("enc/bias") and not decays("norm/scale")
    assert not decays("codebook") and not decays("encoder_vit/blocks/0/norm1/scale")
    assert lr_multiplier("encoder_vit/blocks/0/fc1/kernel", (("encoder_vit", 0.1),)) == 0.1
    assert lr_multiplier("encoder/blocks/0", (("encoder_vit", 0.1),)) == 1.0  # a prefix of the path, not the name
    m = _Two()
    params = nnx.state(m, nnx.Param)
    zeros = jax.tree.map(jnp.zeros_like, params)
    cfg = OptimConfig(lr=0.1, weight_decay=0.5, max_grad_norm=0.0)
    tx = build_optimizer(cfg, params, lr_multipliers=(("enc", 0.1),))
    updates, _ = tx.update(zeros, tx.init(params), params)  # zero gradients: only weight decay moves anything
    flat = {"/".join(str(k) for k in path): v for path, v in nnx.to_flat_state(updates)}
    np.testing.assert_allclose(flat["head/kernel"], -0.1 * 0.5 * params["head"]["kernel"][...], rtol=1e-6)
    np.testing.assert_allclose(flat["enc/kernel"], -0.01 * 0.5 * params["enc"]["kernel"][...], rtol=1e-6)
    for key in ("enc/bias", "head/bias", "norm/scale", "norm/bias", "codebook"):
        np.testing.assert_array_equal(flat[key], 0.0)


def test_checkpointer_keeps_the_last_and_restores_exactly(tmp_path):
    ck = Checkpointer(tmp_path / "ck", every=2, max_to_keep=2)
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.int32(0)}
    for step in range(1, 8):
        ck.maybe_save(step, {"w": tree["w"] * step, "step": jnp.int32(step)})
    ck.manager.wait_until_finished()
    assert ck.manager.all_steps() == [4, 6]
    restored = ck.restore_latest(tree)
    np.testing.assert_array_equal(restored["w"], tree["w"] * 6)
    assert int(restored["step"]) == 6
    ck.close()
    with pytest.raises(ValueError, match="expected >= 1"):
        Checkpointer(tmp_path / "x", every=0)


def test_a_damaged_checkpoint_is_discarded_and_the_previous_good_one_restored(tmp_path, capsys):
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.int32(0)}
    ck = Checkpointer(tmp_path / "ck", every=2, max_to_keep=2)
    for step in range(1, 7):
        ck.maybe_save(step, {"w": tree["w"] * step, "step": jnp.int32(step)})
    ck.close()  # hashes the finished checkpoints

    def flip(step):
        biggest = max(
            (p for p in (tmp_path / "ck" / str(step)).rglob("*") if p.is_file()), key=lambda p: p.stat().st_size
        )
        data = bytearray(biggest.read_bytes())
        data[len(data) // 2] ^= 0x01
        biggest.write_bytes(bytes(data))

    flip(6)
    ck = Checkpointer(tmp_path / "ck", every=2, max_to_keep=2)
    restored = ck.restore_latest(tree)
    assert int(restored["step"]) == 4  # not the damaged step 6
    np.testing.assert_array_equal(restored["w"], tree["w"] * 4)
    err = capsys.readouterr().err
    assert f"checkpoint {tmp_path / 'ck' / '6'}: its bytes changed since it was saved" in err and "discarding" in err
    assert ck.manager.all_steps() == [4]
    flip(4)
    assert ck.restore_latest(tree) is None  # nothing good left: the run starts over
    ck.close()


def test_logger_writes_jsonl_and_tensorboard_events(tmp_path):
    log = MetricLogger(tmp_path / "m.jsonl", tmp_path / "tb")
    for s in (5, 10, 15):
        log.log(s, {"loss": jnp.float32(1.0 / s)}, {"steps_per_s": 3.0})
    log.truncate_after(10)
    log.close()
    rows = [json.loads(line) for line in (tmp_path / "m.jsonl").read_text().splitlines()]
    assert rows == [{"step": 5, "loss": pytest.approx(0.2)}, {"step": 10, "loss": pytest.approx(0.1)}]
    assert "steps_per_s" not in rows[0]  # timings stay out of the (hashed) log
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_a_log_torn_by_a_kill_is_cut_at_the_tear_on_resume(tmp_path):
    log = MetricLogger(tmp_path / "m.jsonl")
    for s in (5, 10):
        log.log(s, {"loss": 1.0})
    with open(tmp_path / "m.jsonl", "a") as f:
        f.write('{"step": 15, "lo')  # the kill landed mid-write
    log.truncate_after(10)
    rows = [json.loads(line) for line in (tmp_path / "m.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10]
    log.log(15, {"loss": 0.5})  # and the resumed run appends cleanly
    assert [json.loads(x)["step"] for x in (tmp_path / "m.jsonl").read_text().splitlines()] == [5, 10, 15]


def test_resume_after_a_kill_reproduces_the_uninterrupted_run(tmp_path, capsys):
    data = moving_squares(32)
    batches = batch_fn(data, 4)
    # committed to the device as the restored state will be: one program serves the first run and the resumed one
    on_device = lambda state: jax.device_put(state, jax.devices()[0])  # noqa: E731
    _, state, step = setup()
    step = jax.jit(step)
    full, _ = fit(on_device(state), step, batches, 8)

    _, state, _ = setup()
    state = on_device(state)
    ck = Checkpointer(tmp_path / "ck", every=3)

    def dies_at_7(k):
        if k == 7:
            raise KeyboardInterrupt  # the process is killed while step 7 is being prepared
        return batches(k)

    with pytest.raises(KeyboardInterrupt):
        fit(state, step, dies_at_7, 8, checkpointer=ck)
    assert ck.latest_step() == 6
    capsys.readouterr()
    _, fresh, _ = setup()  # a new process: fresh init, then the checkpoint
    resumed, _ = fit(fresh, step, batches, 8, checkpointer=ck, desc="latent 0123abcd")
    assert "resumed latent 0123abcd from step 6 of 8" in capsys.readouterr().err  # says so, and from where
    assert int(resumed.step) == 8
    assert params_close(resumed.params, full.params) and params_close(resumed.buffers, full.buffers)
    ck.close()


SHARDED_SCRIPT = r"""
import json, sys, jax, numpy as np
sys.path.insert(0, sys.argv[1])
from lam_helpers import batch_fn, moving_squares, setup
from vipra_jax.train import sharding
assert len(jax.devices()) == 8, jax.devices()
data = moving_squares(32)
out = {}
for name, mesh in (("one", sharding.make_mesh(devices=jax.devices()[:1])), ("eight", sharding.make_mesh(fsdp=2))):
    _, state, step = setup()
    sh = sharding.tree_shardings(state, mesh, min_size=64)
    state = jax.device_put(state, sh)
    step = jax.jit(step, out_shardings=(sh, None))
    rows = []
    for k in range(4):
        state, m = step(state, sharding.shard_batch(batch_fn(data, 8)(k), mesh))
        rows.append([float(m["loss"]), float(m["grad_norm"])])
    out[name] = rows
    if name == "eight":
        kernel = state.params["encoder_vit"]["blocks"][0]["fc1"]["kernel"][...]
        assert len(kernel.sharding.device_set) == 8 and kernel.addressable_shards[0].data.shape != kernel.shape
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_training_on_8_devices_matches_one_device(tmp_path):
    out = run_on_8_devices(tmp_path, SHARDED_SCRIPT, str(Path(__file__).parent))
    # Same losses and gradient norms step by step. (Parameters are not compared leaf by leaf: Adam divides by
    # |g|, so a near-zero gradient whose sign differs in the last bit moves a weight by a whole learning rate.)
    np.testing.assert_allclose(np.array(out["eight"]), np.array(out["one"]), rtol=1e-4)
    assert out["one"][-1][0] < out["one"][0][0]


VIDEO_SHARDED_SCRIPT = r"""
import json, sys, jax, jax.numpy as jnp, numpy as np
from flax import nnx
from vipra_jax.models.batch import TokenBatch
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.train import sharding
from vipra_jax.train.checkpoint import Checkpointer
from vipra_jax.train.optim import OptimConfig, build_optimizer
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn
from vipra_jax.train.state import init_state, make_train_step
assert len(jax.devices()) == 8, jax.devices()
shape = VideoModelShape(TransformerShape(width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128), "bpe", 64, 8, 32, 16,
                        8, 4, 14)
def batch(k):
    r = np.random.default_rng(k)
    return TokenBatch.from_dict({"text_ids": r.integers(3, 64, (8, 8)).astype(np.int32),
            "text_valid": np.ones((8, 8), bool), "frames": r.integers(0, 32, (8, 2, 16)).astype(np.int32),
            "future": r.integers(0, 32, (8, 16)).astype(np.int32),
            "latents": r.integers(0, 8, (8, 14, 4)).astype(np.int32)})
out, states = {}, {}
for name, mesh in (("one", sharding.make_mesh(devices=jax.devices()[:1])), ("eight", sharding.make_mesh(fsdp=4))):
    model = VideoModel(shape, rngs=nnx.Rngs(0))
    tx = build_optimizer(OptimConfig(lr=1e-3), nnx.state(model, nnx.Param))
    graphdef, state = init_state(model, tx, 0)
    sh = sharding.tree_shardings(state, mesh, min_size=256)
    state = jax.device_put(state, sh)
    step = jax.jit(make_train_step(graphdef, tx, make_loss_fn(PretrainWeights())), out_shardings=(sh, None))
    rows = []
    for k in range(4):
        state, m = step(state, sharding.shard_batch(batch(k), mesh))
        rows.append([float(m["loss"]), float(m["grad_norm"])])
    out[name], states[name] = rows, state
q = states["eight"].params["transformer"]["layers"]["q_proj"]["kernel"][...]
assert q.shape == (2, 64, 64) and len(q.sharding.device_set) == 8 and q.addressable_shards[0].data.shape == (2, 16, 64)
# a checkpoint written from the 8-device state restores onto the 1-device layout with the same values
ck = Checkpointer(sys.argv[1], every=1)
ck.maybe_save(4, states["eight"], force=True)
ck.close()
back = Checkpointer(sys.argv[1], every=1).restore_latest(states["one"])
a = jax.tree.leaves(jax.device_get(back.params))
b = jax.tree.leaves(jax.device_get(states["eight"].params))
out["restored_equal"] = all(np.array_equal(x, y) for x, y in zip(a, b))
out["restored_devices"] = len(jax.tree.leaves(back.params)[0].sharding.device_set)
# and the other way: a checkpoint of the 1-device state restores onto the 8-device (data x FSDP) layout
ck = Checkpointer(sys.argv[1] + "_one", every=1)
ck.maybe_save(4, states["one"], force=True)
ck.close()
up = Checkpointer(sys.argv[1] + "_one", every=1).restore_latest(states["eight"])
a = jax.tree.leaves(jax.device_get(up.params))
b = jax.tree.leaves(jax.device_get(states["one"].params))
out["up_equal"] = all(np.array_equal(x, y) for x, y in zip(a, b))
qu = up.params["transformer"]["layers"]["q_proj"]["kernel"][...]
out["up_shard_shape"] = list(qu.addressable_shards[0].data.shape)
out["up_devices"] = len(qu.sharding.device_set)
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_pretraining_matches_one_device_and_checkpoints_move_between_layouts(tmp_path):
    out = run_on_8_devices(tmp_path, VIDEO_SHARDED_SCRIPT, str(tmp_path / "ckpt"))
    np.testing.assert_allclose(np.array(out["eight"]), np.array(out["one"]), rtol=1e-4)  # data x FSDP = one device
    assert out["one"][-1][0] < out["one"][0][0]
    assert out["restored_equal"] and out["restored_devices"] == 1
    assert out["up_equal"] and out["up_devices"] == 8 and out["up_shard_shape"] == [2, 16, 64]  # 1 -> 8 devices
