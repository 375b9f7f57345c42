"""`finetune.model.pixel_encoder resnet`: the token policies read frames t-1, t's pixels through the baseline's
ResNet as extra prefix tokens. Their effect on the output, the prefix cache, the config and ids, and a tiny Scratch-FM
run with it: its loss falls, its validation and offline scores read the pixels, its Policy acts in the closed loop."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from evals import policy_offline
from evals.closed_loop import EpisodeSpec, LoopConfig, PolicyAdapter, evaluate
from stages import finetune
from stages.runner import build
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.data import episode_paths, read_episode
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.loaders.policy import action_shape, load_policy, load_pretrained_weights, make_head
from vipra_jax.models.batch import Actions, Observation, Text, TokenBatch, check, fake
from vipra_jax.models.pixel_encoder import PixelTokens
from vipra_jax.models.text import MINILM_WIDTH
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.video_model import VideoModel, VideoModelShape
from vipra_jax.presets import PRESETS
from vipra_jax.train.pretrain_objective import PretrainWeights, make_loss_fn

TRANSFORMER = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)
VIDEO = VideoModelShape(
    TRANSFORMER, "minilm", 0, 6, image_codes=16, image_tokens=9, latent_codes=8, codes_per_transition=4, latent_chunk=14
)
PIXELS = {"pixel_encoder": "resnet", "pixel_tokens": 3, "pixel_widths": (8, 16), "pixel_keypoints": 4}


def _obs(b: int = 2, seed: int = 0) -> Observation:
    r = np.random.default_rng(seed)
    text = Text(jnp.ones((b, 6), bool), features=jnp.asarray(r.normal(size=(b, 6, MINILM_WIDTH)), jnp.float32))
    frames = jnp.asarray(r.integers(0, 16, (b, 2, 9)), jnp.int32)
    images = jnp.asarray(r.integers(0, 256, (b, 2, 16, 16, 3)), jnp.uint8)
    return Observation(text, frames, images=images)


def _model(**action):
    return make_head(VIDEO, ActionShape(**action), rngs=nnx.Rngs(0))


def _other_images(obs: Observation) -> Observation:
    return obs.replace(images=jnp.asarray(255 - np.asarray(obs.images)))


# ------------------------------------------------------------------------------------------------ the model


@pytest.mark.parametrize("kind", ["fm", "ar"])
def test_the_pixels_change_the_chunk_when_the_tokens_are_fixed_and_only_with_the_encoder(kind):
    from vipra_jax.models.action_norm import ActionBins

    bins = ActionBins.fit(np.random.default_rng(0).normal(size=(500, 7)), 256) if kind == "ar" else None
    obs, key = _obs(), jax.random.key(3)
    with_pixels = make_head(VIDEO, ActionShape(head=kind, **PIXELS), rngs=nnx.Rngs(0), bins=bins)
    without = make_head(VIDEO, ActionShape(head=kind), rngs=nnx.Rngs(0), bins=bins)
    sample = jax.jit(lambda m, o: m.sample_actions(key, o))
    a, b = sample(with_pixels, obs), sample(with_pixels, _other_images(obs))
    assert a.shape == (2, 14, 7) and np.isfinite(np.asarray(a)).all()
    assert np.abs(np.asarray(a) - np.asarray(b)).max() > 1e-3  # the pixels reach the chunk
    np.testing.assert_array_equal(np.asarray(sample(with_pixels, obs)), np.asarray(a))  # and deterministically
    # without the encoder the pixels are never read: the same chunk whatever they are, or with none at all
    c = sample(without, obs)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(sample(without, _other_images(obs))))
    np.testing.assert_array_equal(np.asarray(c), np.asarray(sample(without, obs.replace(images=None))))
    # the tokens still matter with the encoder on
    other_tokens = obs.replace(frames=(obs.frames + 5) % 16)
    assert np.abs(np.asarray(sample(with_pixels, other_tokens)) - np.asarray(a)).max() > 1e-3


def test_the_pixel_tokens_follow_the_image_tokens_in_the_prefix_cache():
    model, obs = _model(**PIXELS), _obs()
    base = model.video.embed_prefix(obs).shape[1]
    x = model.embed_prefix(obs)
    assert x.shape == (2, base + 3, 32)
    # the first positions are the pretrained prefix unchanged; the last three are the pixel tokens
    np.testing.assert_array_equal(np.asarray(x[:, :base]), np.asarray(model.video.embed_prefix(obs)))
    np.testing.assert_allclose(np.asarray(x[:, base:]), np.asarray(model.pixel_tokens(obs.images)), atol=1e-6)
    cache, h_last = model.prefix(obs)
    assert cache.k.shape[2] == base + 3 and h_last.shape == (2, 32)
    # causal prefix: the image tokens' states do not see the pixel tokens, the pixel tokens see the frames
    k_other = model.prefix(_other_images(obs))[0].k
    np.testing.assert_allclose(np.asarray(k_other[:, :, :base]), np.asarray(cache.k[:, :, :base]), atol=1e-6)
    assert np.abs(np.asarray(k_other[:, :, base:]) - np.asarray(cache.k[:, :, base:])).max() > 1e-4
    with pytest.raises(ValueError, match="pixel_encoder resnet reads obs.images"):
        model.prefix(obs.replace(images=None))


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_cached_and_uncached_integration_agree_with_pixel_tokens(attention):
    model, obs = _model(action_attention=attention, **PIXELS), _obs()
    key = jax.random.key(1)
    noise = jax.random.normal(key, (2, 14, 7))  # what sample_actions draws from one key
    cached = jax.jit(lambda m, o, k: m.sample_actions(k, o))(model, obs, key)
    uncached = jax.jit(lambda m, o, n: m.integrate_uncached(o, n))(model, obs, noise)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(uncached), atol=2e-5)


def test_the_spec_and_the_loss_read_the_pixels():
    model = _model(**PIXELS)
    spec_obs, spec_act = model.inputs_spec(2, image_size=16)
    assert spec_obs.images.shape == (2, 2, 16, 16, 3) and spec_obs.images.dtype == jnp.uint8
    obs = _obs()
    check(obs, spec_obs, "obs")
    with pytest.raises(ValueError, match="needs the frames' image_size"):
        model.inputs_spec(2)
    assert _model().inputs_spec(2)[0].images is None
    actions = Actions(jax.random.normal(jax.random.key(0), (2, 14, 7)))
    la, _ = model.compute_loss(jax.random.key(0), obs, actions)
    lb, _ = model.compute_loss(jax.random.key(0), _other_images(obs), actions)
    assert np.isfinite(float(la)) and abs(float(la) - float(lb)) > 1e-5
    # the encoder gets gradients through the loss (it is trained, not a frozen feature)
    grads = nnx.grad(lambda m: m.compute_loss(jax.random.key(0), obs, actions)[0])(model)
    g = jax.tree.leaves(nnx.state(grads.pixel_tokens.encoder))
    assert sum(float(jnp.abs(x).sum()) for x in g) > 0
    jax.eval_shape(lambda o, a: model.compute_loss(jax.random.key(0), o, a), spec_obs, spec_act)
    assert fake(spec_obs).images.dtype == jnp.uint8


def test_pixel_tokens_are_one_resnet_over_both_frames_projected_to_the_width():
    from vipra_jax.models.pixel_encoder import PixelEncoderShape

    enc = PixelTokens(PixelEncoderShape(widths=(8,), keypoints=2), 5, 24, rngs=nnx.Rngs(0))
    images = _obs().images
    out = enc(images)
    assert out.shape == (2, 5, 24)
    swapped = enc(images[:, ::-1])  # frame order matters (t-1 then t)
    assert np.abs(np.asarray(out) - np.asarray(swapped)).max() > 1e-5


# ------------------------------------------------------------------------------------------------ in pretraining

PRE_VIDEO = dataclasses.replace(VIDEO, **PIXELS)  # pretrain.model.pixel_encoder resnet, the policy's layout


def _token_batch(b: int = 2, seed: int = 0) -> TokenBatch:
    r = np.random.default_rng(seed + 1)
    obs = _obs(b, seed).replace(future=jnp.asarray(r.integers(0, 16, (b, 9)), jnp.int32))
    return TokenBatch(obs, jnp.asarray(r.integers(0, 8, (b, 14, 4)), jnp.int32))


def test_pretraining_pixel_tokens_follow_frame_t_and_only_later_segments_read_them():
    spans = PRE_VIDEO.spans()
    assert list(spans) == ["text", "frame_prev", "frame", "pixels", "future", "latents"]
    assert spans["pixels"] == (spans["frame"][0] + 10, 3) and spans["future"][0] == spans["pixels"][0] + 3
    assert PRE_VIDEO.seq_len == VIDEO.seq_len + 3
    video, batch = VideoModel(PRE_VIDEO, rngs=nnx.Rngs(0)), _token_batch()
    assert video.embed_prefix(batch.obs).shape == (2, 6 + 10 + 10 + 3, 32)
    out, other = video(batch), video(batch.replace(obs=_other_images(batch.obs)))
    assert out["future"].shape == (2, 9, 18) and out["latents"].shape == (2, 14, 4, 9)  # vocabularies + markers
    # causal: frame t's logits come before the pixel tokens; the future frame and the latents read them
    np.testing.assert_allclose(np.asarray(out["frame"]), np.asarray(other["frame"]), atol=1e-6)
    assert np.abs(np.asarray(out["future"]) - np.asarray(other["future"])).max() > 1e-4
    assert np.abs(np.asarray(out["latents"]) - np.asarray(other["latents"])).max() > 1e-4
    # the encoder is trained by the pretraining loss (inputs only: no loss term of its own)
    loss = make_loss_fn(PretrainWeights())
    grads = nnx.grad(lambda m: loss(m, batch, 0, None, None)[0])(video)
    assert sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(nnx.state(grads.pixel_tokens))) > 0
    assert set(loss(video, batch, 0, None, None)[1]) == set(
        loss(VideoModel(VIDEO, rngs=nnx.Rngs(0)), batch, 0, None, None)[1]
    )
    spec = PRE_VIDEO.inputs_spec(2, image_size=16)
    assert spec.obs.images.shape == (2, 2, 16, 16, 3) and spec.obs.images.dtype == jnp.uint8
    check(batch, spec, "batch")
    with pytest.raises(ValueError, match="needs the image_size"):
        PRE_VIDEO.inputs_spec(2)
    with pytest.raises(ValueError, match="pixel_encoder resnet reads obs.images"):
        video.embed_prefix(batch.obs.replace(images=None))
    # without the encoder the model is the token-only one: same draws for every other parameter
    plain = nnx.state(VideoModel(VIDEO, rngs=nnx.Rngs(0)))
    with_px = nnx.state(video)
    for (path, a), (path_b, b) in zip(
        jax.tree.leaves_with_path(plain),
        jax.tree.leaves_with_path(nnx.State({k: v for k, v in with_px.items() if k != "pixel_tokens"})),
        strict=True,
    ):
        assert path == path_b
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_policy_of_the_same_layout_starts_from_the_pretrained_pixel_encoder():
    video, obs = VideoModel(PRE_VIDEO, rngs=nnx.Rngs(5)), _obs()
    policy = make_head(PRE_VIDEO, ActionShape(**PIXELS), rngs=nnx.Rngs(0))
    assert load_pretrained_weights(policy, video, "pretrain/abc")
    # the policy's prefix is the pretrained model's, pixel tokens included, at the same positions
    np.testing.assert_allclose(np.asarray(policy.embed_prefix(obs)), np.asarray(video.embed_prefix(obs)), atol=1e-6)
    for a, b in zip(
        jax.tree.leaves(nnx.state(policy.pixel_tokens)), jax.tree.leaves(nnx.state(video.pixel_tokens)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert policy.video.shape.pixels is None  # the encoder is the policy's own module, loaded

    # a policy without pixel tokens takes everything else
    plain = make_head(PRE_VIDEO, ActionShape(), rngs=nnx.Rngs(0))
    assert not load_pretrained_weights(plain, video, "pretrain/abc")
    base = plain.embed_prefix(obs).shape[1]
    np.testing.assert_allclose(
        np.asarray(plain.embed_prefix(obs)), np.asarray(video.embed_prefix(obs)[:, :base]), atol=1e-6
    )

    # a policy with pixel tokens over a model pretrained without keeps its fresh encoder
    fresh = make_head(VIDEO, ActionShape(**PIXELS), rngs=nnx.Rngs(0))
    before = [np.asarray(x) for x in jax.tree.leaves(nnx.state(fresh.pixel_tokens))]
    assert not load_pretrained_weights(fresh, VideoModel(VIDEO, rngs=nnx.Rngs(5)), "pretrain/abc")
    for a, b in zip(before, jax.tree.leaves(nnx.state(fresh.pixel_tokens)), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


@pytest.mark.parametrize(
    "field, value, shown",
    [("pixel_tokens", 2, "2"), ("pixel_widths", (8, 32), r"\[8, 32\]"), ("pixel_keypoints", 8, "8")],
)
def test_a_policy_of_another_pixel_layout_is_refused_in_one_line(field, value, shown):
    video = VideoModel(PRE_VIDEO, rngs=nnx.Rngs(5))
    policy = make_head(PRE_VIDEO, ActionShape(**{**PIXELS, field: value}), rngs=nnx.Rngs(0))
    with pytest.raises(
        ConfigError,
        match=rf"^finetune\.model\.{field}: {shown}, but pretrain/abc was pretrained with pretrain\.model\.{field} ",
    ) as e:
        load_pretrained_weights(policy, video, "pretrain/abc")
    assert "\n" not in str(e.value)


def test_blank_image_tokens_take_the_frames_tokens_out_of_the_prefix_and_keep_the_pixels():
    """`finetune.model.image_tokens blank`: the prefix no longer depends on the frames' tokens (token 0 in every
    image-token position, the layout unchanged); a pixel policy still reads the pixels; `read` is the model before."""
    obs = _obs()
    other_tokens = obs.replace(frames=(obs.frames + 5) % 16)
    read, blank = _model(**PIXELS), _model(**PIXELS, image_tokens="blank")
    p_read, p_blank = read.embed_prefix(obs), blank.embed_prefix(obs)
    assert p_blank.shape == p_read.shape  # the same positions
    np.testing.assert_array_equal(np.asarray(blank.embed_prefix(other_tokens)), np.asarray(p_blank))
    np.testing.assert_array_equal(
        np.asarray(p_blank), np.asarray(read.embed_prefix(obs.replace(frames=jnp.zeros_like(obs.frames))))
    )
    assert np.abs(np.asarray(read.embed_prefix(other_tokens)) - np.asarray(p_read)).max() > 1e-4
    assert np.abs(np.asarray(blank.embed_prefix(_other_images(obs))) - np.asarray(p_blank)).max() > 1e-4
    # the same weights: "blank" changes what the prefix reads, not the parameters
    for a, b in zip(jax.tree.leaves(nnx.state(read)), jax.tree.leaves(nnx.state(blank)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # action.json: the file it was for "read", the setting kept for "blank" (so the loop blanks too)
    assert "image_tokens" not in json.loads(ActionShape(**PIXELS).to_json())
    shape = ActionShape(**PIXELS, image_tokens="blank")
    assert json.loads(shape.to_json())["image_tokens"] == "blank"
    assert ActionShape.from_json(shape.to_json().decode()) == shape
    assert ActionShape.from_json(ActionShape().to_json().decode()).image_tokens == "read"
    with pytest.raises(
        ConfigError, match=r"^finetune\.model\.image_tokens: expected one of 'read', 'blank', got 'none'$"
    ):
        C.override(C.preset("tiny"), {"finetune.model.image_tokens": "none"})


# ------------------------------------------------------------------------------------------------ the config

TINY = C.preset("tiny")


def test_a_bad_pixel_encoder_value_is_one_clear_line():
    with pytest.raises(ConfigError, match=r"^finetune\.model\.pixel_encoder: .*'resnet'") as e:
        C.override(TINY, {"finetune.model.pixel_encoder": "vit"})
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match=r"^finetune\.model\.pixel_tokens: 0; expected at least 1$"):
        C.override(TINY, {"finetune.model.pixel_tokens": 0})
    bad_groups = C.override(TINY, {"finetune.model.pixel_encoder": "resnet", "finetune.model.pixel_widths": (8, 10)})
    with pytest.raises(ConfigError, match=r"^finetune\.model\.pixel_groups: 4 does not divide pixel_widths entry 10"):
        action_shape(bad_groups)
    # off, the encoder's layout is never built, so it is never checked
    assert action_shape(C.override(TINY, {"finetune.model.pixel_widths": (8, 10)})).pixels is None


def test_without_the_encoder_no_pixel_key_reaches_an_id_or_action_json():
    from stages import finetune as ft

    cfg_of = ft.FINETUNE.config_of(TINY)
    assert not [k for k in cfg_of["finetune"]["model"] if k.startswith("pixel_")]
    explicit = C.override(TINY, {"finetune.model.pixel_encoder": "none", "finetune.model.pixel_tokens": 9})
    assert ft.FINETUNE.config_of(explicit) == cfg_of
    on = C.override(TINY, {"finetune.model.pixel_encoder": "resnet"})
    got = ft.FINETUNE_SCRATCH.config_of(on)["finetune"]["model"]
    assert got["pixel_encoder"] == "resnet" and got["pixel_widths"] == [8, 16] and got["pixel_tokens"] == 4
    # a manifest's config gives the encoder back; an old one (no pixel keys) gives none
    assert C.from_dict(ft.FINETUNE.config_of(on)).finetune.model.pixel_encoder == "resnet"
    assert C.from_dict(cfg_of).finetune.model.pixel_encoder == "none"
    # action.json of a policy without the encoder has exactly the keys it had before the encoder existed
    old = {"action_attention", "action_dim", "bins", "dropout", "future_frame_loss", "horizon", "kind"}
    assert set(json.loads(ActionShape().to_json())) == old
    shape = ActionShape(**PIXELS)
    assert ActionShape.from_json(shape.to_json()) == shape


# ------------------------------------------------------------------------------------------------ the stage

PIXEL_SCRATCH = C.override(
    TINY,
    {
        "finetune.init": "scratch",
        "finetune.model.pixel_encoder": "resnet",
        "finetune.run.steps": 30,
        "finetune.run.log_every": 1,
        "finetune.eval_windows": 8,
    },
)


@pytest.fixture(scope="module")
def pixel_scratch(collected, tokenized):
    store, _, demos = collected  # the session store: the policy finds its tokenizer there
    _, tok, _, demo_tokens = tokenized
    inputs = {"demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    return store, build(finetune.FINETUNE_SCRATCH, PIXEL_SCRATCH, 0, store, inputs)


@pytest.mark.slow
def test_a_scratch_fm_with_pixel_tokens_learns_and_its_policy_reads_the_frames(pixel_scratch, collected):
    store, art = pixel_scratch
    rows = [json.loads(x) for x in art.file("metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["fm"] for r in rows[:5]]), np.mean([r["fm"] for r in rows[-5:]])
    assert last < 0.8 * first, (first, last)  # the loss falls on the tiny demos
    action = json.loads(art.file("action.json").read_text())
    assert action["pixel_encoder"] == "resnet" and action["pixel_tokens"] == 4
    assert np.isfinite(art.manifest["metrics"]["val/action_mse"])
    policy = load_policy(store, art)
    assert policy.model.reads_pixels and hasattr(policy.model, "pixel_tokens")
    _, _, demos = collected
    ep = read_episode(episode_paths(demos.path / "episodes")[0])
    frames, instr = np.stack([ep.frames[[0, 1]], ep.frames[[5, 6]]]), [ep.meta.instruction] * 2
    a = policy.act(frames, instr, seed=1)
    assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    np.testing.assert_array_equal(policy.act(frames, instr, seed=1), a)

    # the offline diagnostics carry the frames into the windows and shuffle them with the tokens
    errs = policy_offline.chunk_errors(store, art, windows=8, batch=8)
    s = policy_offline.summarise(errs)
    assert np.isfinite(s["val"]["true"]["mse"]) and s["val"]["true"]["mse"] != s["val"]["shuffled_images"]["mse"]

    # a few closed-loop steps: the loop's rendered frames reach the encoder
    env = BridgeEnv(EnvConfig(image_size=64))
    spec = [EpisodeSpec(T.TASK_INDEX["carrot_on_plate"], T.GRID, 0, 0, 8)]
    loop = LoopConfig(execute=7, segment=8, record=1, backend="native")
    out = evaluate(env, PolicyAdapter(policy), spec, seed=0, num_envs=1, loop=loop)
    assert out.actions.shape == (1, 8, 7) and np.isfinite(out.actions).all()
    assert int(out.policy_calls[0]) == 2  # steps 0 and 7


@pytest.mark.slow
def test_augment_tokens_false_trains_on_the_demos_own_tokens_and_augmented_pixels(
    collected, tokenized, tmp_path, monkeypatch
):
    """`finetune.augment_tokens false` in the stage: the step keeps the batch's precomputed tokens (the un-augmented
    frames', what validation and the loop read) and hands the pixel encoder augmented frames."""
    _, _, demos = collected
    _, tok, _, demo_tokens = tokenized
    seen = {}
    real_train, real_loss = finetune.train_model, finetune.make_loss_fn

    def spy_loss():
        inner = real_loss()

        def loss(model, batch, step, key, frozen):
            seen.setdefault("obs", batch[0])  # the first, eager call below
            return inner(model, batch, step, key, frozen)

        return loss

    def spy_train(model, optim, loss_fn, batch_fn, *args, **kw):
        seen["batch"] = batch_fn(0)
        seen["loss"], _ = loss_fn(model, seen["batch"], 0, jax.random.key(0), kw.get("frozen"))
        return real_train(model, optim, loss_fn, batch_fn, *args, **kw)

    monkeypatch.setattr(finetune, "make_loss_fn", spy_loss)
    monkeypatch.setattr(finetune, "train_model", spy_train)
    cfg = C.override(
        PIXEL_SCRATCH, {"finetune.run.steps": 3, "finetune.augment": True, "finetune.augment_tokens": False}
    )
    inputs = {"demos": demos, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    art = build(finetune.FINETUNE_SCRATCH, cfg, 0, Store(tmp_path), inputs)
    given, stepped = seen["batch"][0], seen["obs"]
    np.testing.assert_array_equal(np.asarray(stepped.frames), np.asarray(given.frames))  # the demos' own tokens
    assert stepped.images.shape == given.images.shape and stepped.images.dtype == np.uint8
    assert not np.array_equal(np.asarray(stepped.images), np.asarray(given.images))  # the pixels are augmented
    assert np.isfinite(float(seen["loss"])) and np.isfinite(art.manifest["metrics"]["val/action_mse"])


# ------------------------------------------------------------------------------------------------ pretrain -> finetune

PIXEL_PRETRAIN = C.override(
    TINY, {"pretrain.model.pixel_encoder": "resnet", "pretrain.run.steps": 40, "pretrain.run.log_every": 1}
)


@pytest.mark.slow
def test_pretraining_with_pixel_tokens_learns_and_a_vipra_policy_starts_from_its_encoder(trained, tokenized):
    from stages import pretrain
    from vipra_jax.loaders.video_model import load_pretrained

    store, videos, _, _, labels, _ = trained
    _, tok, image_tokens, demo_tokens = tokenized
    inputs = {"videos": videos, "labels": labels, "image_tokens": image_tokens, "tokenizer": tok}
    pre = build(pretrain.PRETRAIN, PIXEL_PRETRAIN, 0, store, inputs)
    assert pretrain.PRETRAIN.config_of(PIXEL_PRETRAIN)["pretrain"]["model"]["pixel_encoder"] == "resnet"
    shape = json.loads(pre.file("model.json").read_text())
    assert shape["pixel_encoder"] == "resnet" and shape["pixel_widths"] == [8, 16] and shape["pixel_tokens"] == 4
    rows = [json.loads(x) for x in pre.file("metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["loss"] for r in rows[:5]]), np.mean([r["loss"] for r in rows[-5:]])
    assert last < 0.9 * first, (first, last)
    assert np.isfinite(pre.manifest["metrics"]["val/ce/future"])
    video, _ = load_pretrained(pre)
    assert video.shape.pixels is not None

    # a ViPRA policy with the same pixel layout starts from the pretrained encoder; the video weights are loaded too
    both = C.override(PIXEL_PRETRAIN, {"finetune.model.pixel_encoder": "resnet"})
    ft_inputs = {"pretrain": pre, "demo_image_tokens": demo_tokens, "tokenizer": tok}
    policy, _ = finetune._base_model(both, ft_inputs, 0, [])
    for a, b in zip(
        jax.tree.leaves(nnx.state(policy.pixel_tokens)), jax.tree.leaves(nnx.state(video.pixel_tokens)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        np.asarray(policy.video.image_embed.embedding[...]), np.asarray(video.image_embed.embedding[...])
    )
    # another layout is one line naming both fields; Scratch never reads pretraining's pixel fields
    other = C.override(both, {"finetune.model.pixel_tokens": 2})
    with pytest.raises(
        ConfigError,
        match=r"^finetune\.model\.pixel_tokens: 2, but pretrain/\S+ was pretrained with "
        r"pretrain\.model\.pixel_tokens 4\b",
    ):
        finetune._base_model(other, ft_inputs, 0, [])
    scratch_inputs = {k: v for k, v in ft_inputs.items() if k != "pretrain"}
    bad_pre_layout = C.override(PIXEL_PRETRAIN, {"pretrain.model.pixel_widths": (8, 10), "finetune.init": "scratch"})
    scratch, _ = finetune._base_model(bad_pre_layout, scratch_inputs, 0, ["put the carrot on the plate"])
    assert scratch.video.shape.pixels is None and not hasattr(scratch, "pixel_tokens")


def test_pretraining_refuses_frames_that_do_not_match_their_tokens(monkeypatch):
    from stages import pretrain

    tokens = [np.zeros((5, 9), np.int32), np.zeros((4, 9), np.int32)]
    good = [np.zeros((5, 16, 16, 3), np.uint8), np.zeros((4, 16, 16, 3), np.uint8)]
    monkeypatch.setattr(pretrain, "load_corpus_frames", lambda inputs, x: good)
    assert pretrain._pixel_frames({}, [""], ["a", "b"], tokens, 16) == good
    monkeypatch.setattr(pretrain, "load_corpus_frames", lambda inputs, x: [good[0], np.zeros((4, 32, 32, 3), np.uint8)])
    with pytest.raises(
        ConfigError,
        match=r"^pretrain\.model\.pixel_encoder: b: frames uint8 \[4, 32, 32, 3\], expected uint8 \[T=4, 16, 16, 3\]",
    ) as e:
        pretrain._pixel_frames({}, [""], ["a", "b"], tokens, 16)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_gives_pretraining_and_the_policy_one_pixel_layout(name):
    """So a ViPRA chain with both switches on loads its pretrained encoder instead of stopping at the refusal."""
    from vipra_jax.loaders.policy import PIXEL_LAYOUT

    cfg = C.override(
        C.preset(name), {"pretrain.model.pixel_encoder": "resnet", "finetune.model.pixel_encoder": "resnet"}
    )
    pre, pol = cfg.pretrain.model, cfg.finetune.model
    assert {f: getattr(pre, f) for f in PIXEL_LAYOUT} == {f: getattr(pol, f) for f in PIXEL_LAYOUT}
