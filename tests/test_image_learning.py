"""Small seeded learning tests on pixels: BCQ's and DiscreteBCQ's CnnPolicy (SB3's image preprocessing and NatureCNN)
learn a one-step task from images of random behaviour."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq import BCQ, DiscreteBCQ

SIZE = 36  # the smallest image NatureCNN reads
IMAGE_SPACE = spaces.Box(0, 255, (1, SIZE, SIZE), np.uint8)
SMALL_CNN = {"net_arch": [32], "features_extractor_kwargs": {"features_dim": 32}}


def images(sides: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Dark frames with a bright 6x6 square in the left (side 0) or right (side 1) half, at a random height."""
    frames = rng.integers(0, 30, (len(sides), 1, SIZE, SIZE), dtype=np.uint8)
    for frame, side, row in zip(frames, sides, rng.integers(0, SIZE - 6, len(sides)), strict=True):
        column = 4 if side == 0 else SIZE - 10
        frame[0, row : row + 6, column : column + 6] = 255
    return frames


def one_step_dataset(action_space: spaces.Space, reward_fn, aims=None, n: int = 600, seed: int = 0) -> ReplayBuffer:
    """One-step episodes: the frame, the action (uniformly random, or ``aims[side]`` plus N(0, 0.2) noise), its
    reward, done."""
    rng = np.random.default_rng(seed)
    sides = rng.integers(0, 2, n)
    frames = images(sides, rng)
    buffer = ReplayBuffer(n, IMAGE_SPACE, action_space, device="cpu")
    for frame, side in zip(frames, sides, strict=True):
        if isinstance(action_space, spaces.Discrete):
            action = np.array([[rng.integers(action_space.n)]])
        elif aims is None:
            action = rng.uniform(-1, 1, (1, 1)).astype(np.float32)
        else:
            action = np.clip(aims[side] + rng.normal(0, 0.2, (1, 1)), -1, 1).astype(np.float32)
        buffer.add(frame[None], frame[None], action, np.array([reward_fn(side, action)]), np.ones(1), [{}])
    return buffer


def test_discrete_bcq_learns_which_side_the_square_is_on():
    data = one_step_dataset(spaces.Discrete(2), lambda side, action: float(int(action[0, 0]) == side))
    model = DiscreteBCQ("CnnPolicy", None, replay_buffer=data, batch_size=32, policy_kwargs=SMALL_CNN, seed=0)
    model.learn(300)
    rng = np.random.default_rng(1)
    sides = rng.integers(0, 2, 100)
    actions, _ = model.predict(images(sides, rng), deterministic=True)
    assert np.mean(actions == sides) >= 0.9  # chance: 0.5


@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_bcq_learns_to_aim_at_the_square(variant):
    # Reward -(a - target)^2, target -0.5 for the left half and +0.5 for the right, from noisy demonstrations: BCQ
    # acts among the actions its VAE generates for the frame, so both the VAE and the critic must read the image.
    targets = np.array([-0.5, 0.5])
    data = one_step_dataset(
        spaces.Box(-1, 1, (1,)), lambda side, action: -float((action[0, 0] - targets[side]) ** 2), aims=targets
    )
    model = BCQ(
        "CnnPolicy",
        None,
        replay_buffer=data,
        batch_size=32,
        variant=variant,
        policy_kwargs={**SMALL_CNN, "vae_net_arch": [32], "n_action_samples": 20},
        seed=0,
    )
    model.learn(200)
    rng = np.random.default_rng(1)
    sides = rng.integers(0, 2, 100)
    actions, _ = model.predict(images(sides, rng), deterministic=True)
    # a uniformly random action misses its target by 0.625 on average, the best action blind to the image by 0.5
    assert np.mean(np.abs(actions[:, 0] - targets[sides])) < 0.25
