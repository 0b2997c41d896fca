"""The small teacher must be able to fit 8 fixed pairs: the training loss (docs/method.md)
(VO MSE + lambda_u * matrix-Fisher NLL) is optimised; its regression part, the VO MSE, must drop
by >= 90 % within 200 steps (the NLL has no zero floor: it goes negative as the Fisher
concentrates, so a relative drop of the total would be meaningless).

Labels have a small mean and a per-pair spread dominating the VO MSE: fitting the mean alone
gives ~10 %, so passing needs the network to tell the 8 inputs apart. To keep the test fast the
``small`` configuration runs at 48 x 80 input (same structure, 4 x 5 tokens); Adam at 1e-3
(higher rates saturate the tanh head of this small model).
"""

import pytest
import torch

from xvo.model import build_model, model_config, xvo_loss


@pytest.mark.slow
def test_small_teacher_overfits_eight_pairs():
    torch.manual_seed(0)
    cfg = model_config("small", overrides=["input_size=[48,80]"])
    net = build_model(cfg)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(8, 6, *cfg.input_size, generator=g)
    batch = {
        "translation": torch.cat([torch.randn(8, 2, generator=g) * 0.1, 0.5 + torch.rand(8, 1, generator=g)], 1),
        "euler": torch.randn(8, 3, generator=g) * 2.0,
    }
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first = None
    history = []
    for _ in range(200):
        terms = xvo_loss(net(x), batch, cfg.loss)
        vo = terms["vo"].item()
        history.append(round(vo, 4))
        first = vo if first is None else first
        if vo <= 0.1 * first:
            break
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    assert vo <= 0.1 * first, f"VO loss {first:.3f} -> {vo:.3f} after 200 steps: {history[::20]}"
    assert terms["unc"].item() < 0  # the Fisher concentrated on the labels (uniform = 0)
