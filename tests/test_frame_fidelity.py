"""A rendered frame reaches the tokenizer identically through an episode file and straight from the renderer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from stages.tokenizer import tokenize_frames
from vipra_jax.data import Episode, EpisodeMeta, read_episode, write_episode
from vipra_jax.envs import tasks as T
from vipra_jax.envs.bridge_env import BridgeEnv, EnvConfig
from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer

SIZE = 32
pytestmark = pytest.mark.slow  # compiles the MJX scene's reset and renderer


@pytest.fixture(scope="module")
def renders():
    """uint8 [4, SIZE, SIZE, 3]: the first frame of four tasks' scenes, as the closed loop sees them."""
    env = BridgeEnv(EnvConfig(image_size=SIZE))
    reset = jax.jit(env.reset_to)  # tests/test_envs.py's program (variant traced): the compile cache holds it
    render = jax.jit(lambda d, lay: env.render(d, lay)[0])
    frames = []
    for i, task in enumerate(("spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket")):
        state = reset(jax.random.PRNGKey(i), T.TASK_INDEX[task], T.GRID, i)
        frames.append(np.asarray(render(state.data, state.info["layout"])))
    return np.stack(frames)


@pytest.fixture(scope="module")
def tokenizer():
    return VQTokenizer(
        TokenizerShape(image_size=SIZE, channels=8, downsample=4, levels=(4, 4, 4), res_blocks=1), rngs=nnx.Rngs(0)
    )


def _through_episode(tmp_path, frames, fmt):
    meta = EpisodeMeta("stack_cube", "stack the green block on the yellow block", "widowx250s", 5.0, 0, True)
    return read_episode(write_episode(tmp_path / f"{fmt}.mcap", Episode(frames, None, None, meta), frame_format=fmt))


def test_png_episode_gives_the_renderer_frames_and_tokens_bit_for_bit(tmp_path, renders, tokenizer):
    assert renders.dtype == np.uint8 and renders.std() > 5  # real pictures
    back = _through_episode(tmp_path, renders, "png").frames
    np.testing.assert_array_equal(back, renders)
    # training path (stored frames, the tokens stage) vs the closed loop's path (the policy tokenises the render)
    stored = tokenize_frames(tokenizer, back, batch=4)
    live = np.asarray(tokenizer.tokenize(jnp.asarray(renders).astype(jnp.float32) / 255.0)).reshape(len(renders), -1)
    assert stored.shape == (4, (SIZE // 4) ** 2)
    np.testing.assert_array_equal(stored, live)


def test_jpeg_episode_changes_the_renderer_frames(tmp_path, renders):
    back = _through_episode(tmp_path, renders, "jpeg").frames
    diff = np.abs(back.astype(np.int16) - renders.astype(np.int16))
    assert diff.max() > 8  # what the png default fixes: JPEG moves hard-edged renders' pixels
