"""The contrastive feature loss of CTRL (Zhang et al., 2022) used by RepMT-SAC and CTRL-SAC."""

import torch as th
from torch.nn import functional as F


def contrastive_loss(phi: th.Tensor, mu: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Cross-entropy over the B x B logits ``<phi(s_i, a_i), mu(s'_j)>``.

    Row i's positive is its own next state s'_i (the diagonal); the other next states of the batch
    are the negatives. This is the sampled form of fitting P(s'|s,a) ~ <phi(s,a), mu(s')>.
    Computed in float32 whatever the input precision; ``F.cross_entropy`` uses a numerically
    stable log-softmax. With uninformative features the loss is log(B).

    :param phi: features phi(s, a), shape (B, d), or (n, B, d) for an ensemble of n feature
        maps, each fitted against the same mu (the loss and accuracy are then their means)
    :param mu: next-state features mu(s'), shape (B, d)
    :return: the loss and the top-1 accuracy (fraction of rows whose largest logit is the
        diagonal)
    """
    with th.autocast(device_type=phi.device.type, enabled=False):
        logits = phi.float() @ mu.float().T  # (B, B) or (n, B, B)
        batch_size = logits.shape[-1]
        logits = logits.reshape(-1, batch_size)
        labels = th.arange(batch_size, device=logits.device).repeat(logits.shape[0] // batch_size)
        loss = F.cross_entropy(logits, labels)
    with th.no_grad():
        # (amax is much faster than argmax on CPU; a tie with the diagonal counts as a hit)
        positives = logits.gather(1, labels.unsqueeze(1)).squeeze(1)
        accuracy = (positives >= logits.amax(dim=1)).float().mean()
    return loss, accuracy


def feature_spread(phi: th.Tensor) -> th.Tensor:
    """
    Mean over the feature dimensions of the standard deviation of phi over the batch.

    Falls to 0 when the features collapse to a constant. (Written out: ``Tensor.std(dim=0)`` is
    several times slower on CPU.)

    :param phi: features, shape (B, d) or (n, B, d) (then the mean over the n feature maps)
    :return: a scalar tensor, without gradient
    """
    with th.no_grad():
        centred = phi - phi.mean(dim=-2, keepdim=True)
        return centred.square().mean(dim=-2).sqrt().mean()
