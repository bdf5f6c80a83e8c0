"""BlockHoldout: the training and calibration blocks of one stereo dataset."""
import pytest
import torch

from bayesrisk.stereo.datasets import BlockHoldout, holdout_block_mask


class _Pairs(torch.utils.data.Dataset):
    def __init__(self, shapes, with_gt=True):
        self.shapes, self.with_gt = shapes, with_gt

    def __len__(self):
        return len(self.shapes)

    def __getitem__(self, i):
        h, w = self.shapes[i]
        g = torch.Generator().manual_seed(i)
        sample = {"left": torch.rand(3, h, w, generator=g), "right": torch.rand(3, h, w, generator=g), "name": f"s{i}"}
        if self.with_gt:
            disp = 1 + 10 * torch.rand(h, w, generator=g)
            valid = torch.rand(h, w, generator=g) > 0.1
            sample.update(disparity=torch.where(valid, disp, torch.zeros(())), valid=valid)
        return sample


def test_the_two_parts_split_the_valid_pixels():
    data = _Pairs([(70, 100), (64, 64)])
    train, held = BlockHoldout(data, "train", seed=3), BlockHoldout(data, "holdout", seed=3)
    for i in range(len(data)):
        full, a, b = data[i], train[i], held[i]
        assert not (a["valid"] & b["valid"]).any()
        assert torch.equal(a["valid"] | b["valid"], full["valid"])
        assert (a["disparity"][~a["valid"]] == 0).all() and (b["disparity"][~b["valid"]] == 0).all()
        assert torch.equal(a["disparity"][a["valid"]], full["disparity"][a["valid"]])
        assert torch.equal(a["left"], full["left"]) and a["name"] == full["name"]
    again = BlockHoldout(data, "holdout", seed=3)[0]["valid"]
    assert torch.equal(again, held[0]["valid"])  # a pure function of (seed, index)
    assert not torch.equal(BlockHoldout(data, "holdout", seed=4)[0]["valid"], again)


def test_mask_draws_the_requested_share_of_whole_blocks():
    mask = holdout_block_mask((96, 128), 0, fraction=0.25, block_size=32, seed=0)
    assert mask.shape == (96, 128) and mask.sum() == 3 * 32 * 32  # 12 blocks, 3 held out
    blocks = mask.reshape(3, 32, 4, 32)
    assert all(blocks[r, :, c, :].all() or not blocks[r, :, c, :].any() for r in range(3) for c in range(4))
    edge = holdout_block_mask((40, 50), 1, fraction=0.99, block_size=32, seed=0)  # 4 blocks, last ones cut
    assert edge.shape == (40, 50) and 0 < edge.sum() < edge.size  # at most all but one block
    with pytest.raises(ValueError, match="nothing to split"):
        holdout_block_mask((20, 20), 0, block_size=32)


@pytest.mark.parametrize("kwargs, match", [
    (dict(part="test"), "part must be one of"),
    (dict(part="train", fraction=0.0), "fraction must be"),
    (dict(part="train", fraction=1), "fraction must be"),
    (dict(part="train", fraction=True), "fraction must be"),
    (dict(part="train", block_size=0), "block_size must be"),
    (dict(part="train", block_size=8.0), "block_size must be"),
])
def test_bad_arguments_are_named(kwargs, match):
    part = kwargs.pop("part")
    with pytest.raises(ValueError, match=match):
        BlockHoldout(_Pairs([(64, 64)]), part, **kwargs)


def test_samples_without_ground_truth_are_refused():
    with pytest.raises(ValueError, match="no ground truth"):
        BlockHoldout(_Pairs([(64, 64)], with_gt=False), "holdout")[0]
