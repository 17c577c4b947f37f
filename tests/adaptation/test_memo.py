import torch

from safepred.adaptation.memo import (
    IMAGE_OPS,
    MEMO,
    augment_image,
    augment_latent,
    equalize,
    marginal_entropy,
    posterize,
    solarize,
)
from safepred.models import CNNEvaluator, LatentEvaluator


def test_image_augmentations_keep_shape_and_range():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 32, 32)
    for _ in range(4 * len(IMAGE_OPS)):
        y = augment_image(x, g)
        assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1
    assert torch.allclose(solarize(torch.tensor([[[0.2, 0.9]]]), 0.5),
                          torch.tensor([[[0.2, 0.1]]]))
    assert posterize(x, 2).unique().numel() <= 4
    eq = equalize(x * 0.3)
    assert eq.max() > 0.9  # spread over the full range


def test_memo_lowers_entropy_and_changes_weights_only_inside_the_call():
    torch.manual_seed(0)
    model = CNNEvaluator(32, outputs=1)
    x = torch.rand(3, 32, 32)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    memo = MEMO(model, views=8, lr=0.05, steps=3)
    g = torch.Generator().manual_seed(1)

    def entropy():
        with torch.no_grad():
            model.eval()
            return marginal_entropy(model(torch.stack([augment_image(x, g) for _ in range(32)])))

    h0 = entropy()
    # adapt without restoring to see the effect of the steps
    memo.episodic = False
    memo.adapt_and_predict(x)
    assert entropy() < h0
    changed = any(not torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert changed
    # episodic (the default): the call leaves the weights exactly as they were
    model.load_state_dict(before)
    memo = MEMO(model, views=8, lr=0.05, steps=3)
    p = memo.predict(torch.stack([x, x]))
    assert p.shape == (2,) and ((p >= 0) & (p <= 1)).all()
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_norm_only_adaptation_and_latent_evaluator():
    model = CNNEvaluator(32, outputs=1)
    memo = MEMO(model, adapt="norm")
    names = {id(p) for p in memo.parameters()}
    assert names and all(id(p) not in names for p in model.head.parameters())
    lat = LatentEvaluator(8, 8)
    m2 = MEMO(lat, augment=augment_latent, views=6, steps=1)
    p = m2.predict(torch.randn(3, 2, 8))
    assert p.shape == (3,)
