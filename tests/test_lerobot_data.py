"""LeRobot datasets as demonstrations (``rfd_torchrl.data.lerobot``): an exact round trip through LeRobot's format."""
from __future__ import annotations

import pytest
import torch

from rfd_torchrl.data.lerobot import LANG_MASK, LANG_TOKENS, load_lerobot_demos, write_lerobot_dataset


def _episode(T: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"observation.images.image": torch.randint(0, 256, (T, 3, 8, 8), generator=g, dtype=torch.uint8),
            "observation.state": torch.randn(T, 8, generator=g), "action": torch.randn(T, 7, generator=g)}


def test_round_trip_is_exact_with_tokens_and_memmap(tmp_path):
    episodes = [_episode(4, 0), _episode(6, 1), _episode(3, 2)]
    tasks = ["open the drawer", "push the plate", "open the drawer"]
    root = write_lerobot_dataset(tmp_path / "ds", "local/rt", episodes, tasks, fps=10)

    def tokenize(texts):  # a stand-in tokenizer: the text's length and first letter, padded to 3
        tokens = torch.tensor([[len(t), ord(t[0]), 0] for t in texts])
        return tokens, tokens != 0

    demos = load_lerobot_demos("local/rt", root=root, storage_dir=tmp_path / "steps", tokenize=tokenize,
                               features={"observation.images.image": "image", "observation.state": "state"},
                               expected={"observation.images.image": (3, 8, 8), "observation.state": (8,)})
    assert demos.is_memmap and demos.lengths.tolist() == [4, 6, 3]
    for e, (episode, task) in enumerate(zip(episodes, tasks)):
        got = demos.episode(e)
        assert got["observation", "image"].dtype == torch.uint8
        assert torch.equal(got["observation", "image"], episode["observation.images.image"])  # PNG: lossless
        torch.testing.assert_close(got["observation", "state"], episode["observation.state"])
        torch.testing.assert_close(got["action"], episode["action"])
        assert got["observation", LANG_TOKENS].tolist() == [[len(task), ord(task[0]), 0]] * len(episode["action"])
        assert got["observation", LANG_MASK].dtype == torch.bool
    assert demos.metadata["tasks"] == ["open the drawer", "push the plate"]
    first = load_lerobot_demos("local/rt", root=root, features={"observation.state": "state"}, max_episodes=2)
    assert first.num_episodes == 2


def test_mismatched_or_missing_features_are_named(tmp_path):
    root = write_lerobot_dataset(tmp_path / "ds", "local/mm", [_episode(3, 0)], ["lift"], fps=10)
    with pytest.raises(ValueError, match="'observation.images.image' has shape \\(8, 8, 3\\), the policy reads "
                                         "\\(3, 16, 16\\)"):
        load_lerobot_demos("local/mm", root=root, features={"observation.images.image": "image"},
                           expected={"observation.images.image": (3, 16, 16)})
    with pytest.raises(ValueError, match="no feature 'observation.images.image2'"):
        load_lerobot_demos("local/mm", root=root, features={"observation.images.image2": "wrist_image"})
    with pytest.raises(ValueError, match="one task string per episode"):
        write_lerobot_dataset(tmp_path / "ds2", "local/x", [_episode(3, 0)], [], fps=10)
