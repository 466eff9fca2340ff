//! HRNetV2-W48 (Wang et al.), the layout of HRNet-Semantic-Segmentation that the official MemSeg
//! code uses: a stride-4 stem, four stages of parallel branches (48, 96, 192, 384 channels at
//! strides 4, 8, 16, 32) exchanging information in fusion layers, and the four branches upsampled
//! to stride 4 and concatenated (720 channels), which is where the memory sits.

use crate::layers::{Activation, ConvBn, ConvSpec, resize_bilinear};
use crate::resnet::{BasicBlock, Block, Bottleneck};
use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use memseg_nn::dist::Group;

/// Branch widths of W48.
pub const WIDTHS: [usize; 4] = [48, 96, 192, 384];
/// HRNet-Semantic-Segmentation upsamples branches with align_corners = False (its config default).
pub const ALIGN_CORNERS: bool = false;

fn basic(inp: usize, out: usize, device: &Device) -> Block {
    Block::Basic(BasicBlock {
        conv1: ConvBn::new(ConvSpec::new(inp, out, 3), Activation::Relu, device),
        conv2: ConvBn::new(ConvSpec::new(out, out, 3), Activation::None, device),
        downsample: (inp != out).then(|| ConvBn::new(ConvSpec::new(inp, out, 1), Activation::None, device)),
    })
}

fn run_blocks(blocks: &[Block], mut x: Tensor<4>, group: &Group) -> Tensor<4> {
    for b in blocks {
        x = b.forward(x, group);
    }
    x
}

/// How branch `from` reaches branch `to` in a fusion layer.
// Built once per network; boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum FusePath {
    /// A lower-resolution branch: 1x1 conv + BN, then bilinear upsampling.
    Up(ConvBn),
    /// A higher-resolution branch: stride-2 3x3 conv + BN steps (ReLU between them).
    Down(Vec<ConvBn>),
}

#[derive(Module, Debug)]
pub struct HighResolutionModule {
    pub branches: Vec<Vec<Block>>,
    /// fuse[to][from], `None` for the branch itself; one output per branch.
    pub fuse: Vec<Vec<Option<FusePath>>>,
}

impl HighResolutionModule {
    fn new(widths: &[usize], blocks: usize, outputs: usize, device: &Device) -> Self {
        let branches = widths
            .iter()
            .map(|&w| (0..blocks).map(|_| basic(w, w, device)).collect())
            .collect();
        let fuse = (0..outputs)
            .map(|to| {
                (0..widths.len())
                    .map(|from| {
                        if from == to {
                            None
                        } else if from > to {
                            Some(FusePath::Up(ConvBn::new(
                                ConvSpec::new(widths[from], widths[to], 1),
                                Activation::None,
                                device,
                            )))
                        } else {
                            let steps = to - from;
                            Some(FusePath::Down(
                                (0..steps)
                                    .map(|k| {
                                        let last = k + 1 == steps;
                                        let out = if last { widths[to] } else { widths[from] };
                                        let act = if last { Activation::None } else { Activation::Relu };
                                        ConvBn::new(ConvSpec::new(widths[from], out, 3).stride(2), act, device)
                                    })
                                    .collect(),
                            ))
                        }
                    })
                    .collect()
            })
            .collect();
        Self { branches, fuse }
    }

    fn forward(&self, xs: Vec<Tensor<4>>, group: &Group) -> Vec<Tensor<4>> {
        let ys: Vec<Tensor<4>> = self
            .branches
            .iter()
            .zip(xs)
            .map(|(b, x)| run_blocks(b, x, group))
            .collect();
        if ys.len() == 1 {
            return ys;
        }
        self.fuse
            .iter()
            .enumerate()
            .map(|(to, paths)| {
                let [_, _, h, w] = ys[to].dims();
                let mut sum: Option<Tensor<4>> = None;
                for (from, path) in paths.iter().enumerate() {
                    let y = match path {
                        None => ys[from].clone(),
                        Some(FusePath::Up(c)) => {
                            resize_bilinear(c.forward(ys[from].clone(), group), [h, w], ALIGN_CORNERS)
                        }
                        Some(FusePath::Down(steps)) => steps.iter().fold(ys[from].clone(), |x, c| c.forward(x, group)),
                    };
                    sum = Some(match sum {
                        Some(s) => s + y,
                        None => y,
                    });
                }
                relu(sum.expect("at least one branch"))
            })
            .collect()
    }
}

/// The transition that opens a stage: adapts existing branches' widths and adds a new branch by
/// a stride-2 conv from the lowest-resolution one.
#[derive(Module, Debug)]
pub struct Transition {
    pub paths: Vec<Option<ConvBn>>,
}

#[derive(Module, Debug)]
pub struct HrNet {
    pub stem: Vec<ConvBn>,
    pub layer1: Vec<Block>,
    pub transitions: Vec<Transition>,
    pub stages: Vec<Vec<HighResolutionModule>>,
}

impl HrNet {
    pub const OUT_CHANNELS: usize = 48 + 96 + 192 + 384;

    pub fn w48(device: &Device) -> Self {
        let stem = vec![
            ConvBn::new(ConvSpec::new(3, 64, 3).stride(2), Activation::Relu, device),
            ConvBn::new(ConvSpec::new(64, 64, 3).stride(2), Activation::Relu, device),
        ];
        let layer1 = (0..4)
            .map(|i| {
                let inp = if i == 0 { 64 } else { 256 };
                Block::Bottleneck(Bottleneck {
                    conv1: ConvBn::new(ConvSpec::new(inp, 64, 1), Activation::Relu, device),
                    conv2: ConvBn::new(ConvSpec::new(64, 64, 3), Activation::Relu, device),
                    conv3: ConvBn::new(ConvSpec::new(64, 256, 1), Activation::None, device),
                    downsample: (i == 0).then(|| ConvBn::new(ConvSpec::new(64, 256, 1), Activation::None, device)),
                })
            })
            .collect();
        // (branches, modules) of stages 2, 3, 4; 4 basic blocks per branch.
        let layout = [(2, 1), (3, 4), (4, 3)];
        let mut transitions = Vec::new();
        let mut stages = Vec::new();
        let mut prev: Vec<usize> = vec![256];
        for (branches, modules) in layout {
            let widths = &WIDTHS[..branches];
            let paths = (0..branches)
                .map(|i| {
                    if i < prev.len() {
                        (prev[i] != widths[i])
                            .then(|| ConvBn::new(ConvSpec::new(prev[i], widths[i], 3), Activation::Relu, device))
                    } else {
                        let from = *prev.last().unwrap();
                        Some(ConvBn::new(
                            ConvSpec::new(from, widths[i], 3).stride(2),
                            Activation::Relu,
                            device,
                        ))
                    }
                })
                .collect();
            transitions.push(Transition { paths });
            stages.push(
                (0..modules)
                    .map(|_| HighResolutionModule::new(widths, 4, branches, device))
                    .collect(),
            );
            prev = widths.to_vec();
        }
        Self {
            stem,
            layer1,
            transitions,
            stages,
        }
    }

    /// The four branches upsampled to stride 4 and concatenated (720 channels). HRNet has no
    /// aux head in the official configs, so the first output repeats the second.
    pub fn forward(&self, mut x: Tensor<4>, group: &Group) -> Tensor<4> {
        for s in &self.stem {
            x = s.forward(x, group);
        }
        let x = run_blocks(&self.layer1, x, group);
        let mut xs = vec![x];
        for (t, stage) in self.transitions.iter().zip(&self.stages) {
            let last = xs.last().unwrap().clone();
            xs = t
                .paths
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let input = if i < xs.len() { xs[i].clone() } else { last.clone() };
                    match p {
                        Some(c) => c.forward(input, group),
                        None => input,
                    }
                })
                .collect();
            for m in stage {
                xs = m.forward(xs, group);
            }
        }
        let [_, _, h, w] = xs[0].dims();
        let ups: Vec<Tensor<4>> = xs
            .into_iter()
            .enumerate()
            .map(|(i, x)| {
                if i == 0 {
                    x
                } else {
                    resize_bilinear(x, [h, w], ALIGN_CORNERS)
                }
            })
            .collect();
        Tensor::cat(ups, 1)
    }
}
