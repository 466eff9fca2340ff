//! Losses that Burn does not provide in the form segmentation needs.

use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};

/// The label value that marks pixels without ground truth.
pub const IGNORE_INDEX: i64 = 255;

/// Cross entropy over B x C x H x W logits against B x H x W labels, ignoring `IGNORE_INDEX`,
/// as `torch.nn.CrossEntropyLoss(weight, ignore_index=255)`: the mean over the non-ignored
/// pixels, weighted by the class weights when given (sum of w[y] * nll / sum of w[y]).
/// Burn's own `CrossEntropyLoss` gathers before masking and panics on 255.
pub fn masked_cross_entropy(logits: Tensor<4>, labels: Tensor<3, Int>, class_weights: Option<&Tensor<1>>) -> Tensor<1> {
    let (weighted_nll, weight) = masked_cross_entropy_sums(logits, labels, class_weights);
    weighted_nll / weight.clamp_min(f32::MIN_POSITIVE)
}

/// The two sums of [`masked_cross_entropy`]: sum of w[y] * nll and sum of w[y] over the
/// non-ignored pixels. Data-parallel training divides the first by the second summed over all
/// ranks, so the loss is normalised by the global count, not by each rank's.
pub fn masked_cross_entropy_sums(
    logits: Tensor<4>,
    labels: Tensor<3, Int>,
    class_weights: Option<&Tensor<1>>,
) -> (Tensor<1>, Tensor<1>) {
    let logp = log_softmax(logits, 1);
    let valid = labels.clone().not_equal_elem(IGNORE_INDEX);
    let safe = labels.mask_fill(valid.clone().bool_not(), 0);
    let index = safe.clone().unsqueeze_dim::<4>(1);
    let nll = logp.gather(1, index).squeeze_dim::<3>(1).neg();
    let mut weight = valid.float();
    if let Some(w) = class_weights {
        let [b, h, wd] = safe.dims();
        let per_pixel = w.clone().select(0, safe.reshape([b * h * wd])).reshape([b, h, wd]);
        weight = weight * per_pixel;
    }
    ((nll * weight.clone()).sum(), weight.sum())
}
