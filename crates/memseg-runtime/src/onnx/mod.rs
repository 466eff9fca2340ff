//! ONNX export of a compiled network: the runtime's own forward pass ([`crate::exec::Exec`])
//! recorded as an opset-17 graph, BatchNorm already folded and the memory items baked in as
//! constants. Only standard operators are written (Conv, Relu, Clip, Add, MaxPool,
//! GlobalAveragePool, MatMul, Resize, Concat, Reshape, Transpose, Softmax, ReduceL2, ReduceMax,
//! ReduceSum, Div, Mul, ArgMax, Cast, and for int8 networks QuantizeLinear and
//! DequantizeLinear), so TensorRT, OpenVINO, ONNX Runtime and tract all read the file.

mod proto;

use crate::FastModel;
use crate::conv::{Act, Conv};
use crate::exec::Exec;
use crate::memory_read::MemoryRead;
use crate::quant::Int8Conv;
use proto::Message;

/// What the exported graph returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnnxOutput {
    /// `logits`: float, N x classes x H x W.
    Logits,
    /// `mask`: uint8 class ids, N x H x W (argmax inside the graph).
    Mask,
}

#[derive(Clone, Debug)]
pub struct OnnxOptions {
    /// A fixed input height and width; `None` leaves them symbolic (`height`, `width`).
    pub size: Option<(usize, usize)>,
    /// A fixed batch size; `None` leaves it symbolic (`batch`).
    pub batch: Option<usize>,
    pub output: OnnxOutput,
    /// Take RGB in 0..255 and normalise inside the graph (x - mean) / std, instead of an input
    /// already normalised as in training.
    pub normalize: Option<([f32; 3], [f32; 3])>,
    /// Extra `metadata_props` (key, value), e.g. class names and colours.
    pub metadata: Vec<(String, String)>,
}

const OPSET: i64 = 17;
/// ONNX IR version 8 goes with opsets up to 18.
const IR_VERSION: i64 = 8;
const FLOAT: i64 = 1;
const UINT8: i64 = 2;
const INT8: i64 = 3;
const INT32: i64 = 6;
const INT64: i64 = 7;

/// A value of the graph: its name, channels, and spatial size when the input size is fixed.
#[derive(Clone, Debug)]
pub(crate) struct Value {
    name: String,
    channels: usize,
    hw: Option<(usize, usize)>,
}

enum Attr<'a> {
    Int(&'a str, i64),
    Ints(&'a str, &'a [i64]),
    Str(&'a str, &'a str),
}

fn attribute(a: &Attr) -> Message {
    // AttributeProto: name 1, i 3, s 4, ints 8, type 20 (INT 2, STRING 3, INTS 7).
    match a {
        Attr::Int(n, v) => Message::new().string(1, n).int(3, *v).int(20, 2),
        Attr::Str(n, v) => Message::new().string(1, n).bytes(4, v.as_bytes()).int(20, 3),
        Attr::Ints(n, v) => Message::new().string(1, n).packed_ints(8, v).int(20, 7),
    }
}

fn dims_i64(dims: &[usize]) -> Vec<i64> {
    dims.iter().map(|&d| d as i64).collect()
}

/// Records operators as ONNX nodes.
struct Recorder {
    nodes: Vec<Message>,
    initializers: Vec<Message>,
    counter: usize,
    /// Small constants every use can share (shapes, slice bounds, clip limits), by key.
    shared: std::collections::HashMap<&'static str, String>,
    /// Convolutions met that hold only Winograd-domain weights (the file cannot be written).
    winograd_convs: usize,
}

impl Recorder {
    fn fresh(&mut self, hint: &str) -> String {
        self.counter += 1;
        format!("{hint}_{}", self.counter)
    }

    fn tensor(&mut self, hint: &str, dims: &[usize], data_type: i64, raw: Vec<u8>) -> String {
        let name = self.fresh(hint);
        // TensorProto: dims 1, data_type 2, name 8, raw_data 9 (little-endian).
        self.initializers.push(
            Message::new()
                .packed_ints(1, &dims_i64(dims))
                .int(2, data_type)
                .string(8, &name)
                .bytes(9, &raw),
        );
        name
    }

    fn floats(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        assert_eq!(dims.iter().product::<usize>(), data.len(), "{hint}: shape and data");
        self.tensor(hint, dims, FLOAT, data.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    fn ints(&mut self, hint: &str, data: &[i64]) -> String {
        self.tensor(
            hint,
            &[data.len()],
            INT64,
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    fn scalar(&mut self, hint: &str, v: f32) -> String {
        self.floats(hint, &[], &[v])
    }

    /// One initializer per `key` for the whole graph, made on first use; the key names the
    /// value, so every caller of a key must ask for the same constant.
    fn shared(&mut self, key: &'static str, make: impl FnOnce(&mut Self, &str) -> String) -> String {
        if let Some(name) = self.shared.get(key) {
            return name.clone();
        }
        let name = make(self, key);
        self.shared.insert(key, name.clone());
        name
    }

    /// One node with one output; returns the output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attrs: &[Attr]) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node_named(op, inputs, attrs, &out);
        out
    }

    fn node_named(&mut self, op: &str, inputs: &[&str], attrs: &[Attr], out: &str) {
        // NodeProto: input 1, output 2, name 3, op_type 4, attribute 5.
        let mut m = Message::new();
        for i in inputs {
            m = m.string(1, i);
        }
        m = m.string(2, out).string(3, out).string(4, op);
        for a in attrs {
            m = m.message(5, &attribute(a));
        }
        self.nodes.push(m);
    }

    fn value(&self, name: String, channels: usize, hw: Option<(usize, usize)>) -> Value {
        Value { name, channels, hw }
    }

    /// An int8 convolution's operands in QDQ form (what ONNX Runtime, OpenVINO and TensorRT
    /// turn into int8 kernels): the input through QuantizeLinear → DequantizeLinear with its u8
    /// scale and zero point, the int8 weights and the int32 bias (scale input x weight scale,
    /// per output channel) through DequantizeLinear.
    fn qdq_operands(&mut self, c: &Conv, q: &Int8Conv, x: &Value) -> (String, String, String) {
        let per_out = if c.depthwise { 1 } else { c.cin };
        let (input, w) = self.qdq_input_and_weights(q, &x.name, (c.cout, per_out, c.k));
        let b_scales: Vec<f32> = q.weight_scale.iter().map(|s| s * q.input.scale).collect();
        let bq: Vec<i32> = c
            .bias
            .iter()
            .zip(&b_scales)
            .map(|(b, s)| (b / s).round_ties_even().clamp(i32::MIN as f32, i32::MAX as f32) as i32)
            .collect();
        let bq = self.tensor(
            "bias_q",
            &[c.cout],
            INT32,
            bq.iter().flat_map(|v| v.to_le_bytes()).collect(),
        );
        let b_scale = self.floats("bias_scale", &[c.cout], &b_scales);
        let b_zero = self.tensor("bias_zero_point", &[c.cout], INT32, vec![0; 4 * c.cout]);
        let bdq = self.node("DequantizeLinear", &[&bq, &b_scale, &b_zero], &[Attr::Int("axis", 0)]);
        (input, w, bdq)
    }

    /// The input `x` through QuantizeLinear → DequantizeLinear in `q`'s input quantisation, and
    /// `q`'s weights (`cout x per_out x k x k`) through DequantizeLinear per output channel.
    fn qdq_input_and_weights(
        &mut self,
        q: &Int8Conv,
        x: &str,
        (cout, per_out, k): (usize, usize, usize),
    ) -> (String, String) {
        let scale = self.scalar("x_scale", q.input.scale);
        let zero = self.tensor("x_zero_point", &[], UINT8, vec![q.input.zero_point]);
        let xq = self.node("QuantizeLinear", &[x, &scale, &zero], &[]);
        let xdq = self.node("DequantizeLinear", &[&xq, &scale, &zero], &[]);
        let wq = q.weights_oihw(cout, per_out, k * k);
        let wq = self.tensor(
            "weight_q",
            &[cout, per_out, k, k],
            INT8,
            wq.iter().map(|&v| v as u8).collect(),
        );
        let w_scale = self.floats("weight_scale", &[cout], &q.weight_scale);
        let w_zero = self.tensor("weight_zero_point", &[cout], INT8, vec![0; cout]);
        let wdq = self.node("DequantizeLinear", &[&wq, &w_scale, &w_zero], &[Attr::Int("axis", 0)]);
        (xdq, wdq)
    }

    /// Flattens N x C x H x W to N x C x (H*W).
    fn flatten_spatial(&mut self, x: &Value) -> String {
        let shape = self.shared("flat_shape", |r, k| r.ints(k, &[0, 0, -1]));
        self.node("Reshape", &[&x.name, &shape], &[])
    }

    fn transpose_last(&mut self, x: &str) -> String {
        self.node("Transpose", &[x], &[Attr::Ints("perm", &[0, 2, 1])])
    }

    /// `x + gamma * o`, with `o` (N x C x HW) reshaped back to the shape of `x`.
    fn residual(&mut self, o: &str, x: &Value, gamma: f32) -> Value {
        let shape = self.node("Shape", &[&x.name], &[]);
        let o = self.node("Reshape", &[o, &shape], &[]);
        let g = self.scalar("gamma", gamma);
        let scaled = self.node("Mul", &[&o, &g], &[]);
        let out = self.node("Add", &[&x.name, &scaled], &[]);
        self.value(out, x.channels, x.hw)
    }

    /// `H x W` matrix rows of PyTorch's adaptive average pooling along one axis.
    fn pooling_matrix(len: usize, bins: usize) -> Vec<f32> {
        let mut m = vec![0.0; bins * len];
        for b in 0..bins {
            let (lo, hi) = (b * len / bins, ((b + 1) * len).div_ceil(bins));
            for i in lo..hi {
                m[b * len + i] = 1.0 / (hi - lo) as f32;
            }
        }
        m
    }
}

/// The OIHW weights of a compiled convolution (it stores them as `[tap][cin][cout]`, or
/// `[tap][c]` when depthwise).
fn oihw(c: &Conv) -> (Vec<f32>, [usize; 4]) {
    let taps = c.k * c.k;
    let per_out = if c.depthwise { 1 } else { c.cin };
    let dense = c.dense_weight();
    let mut w = vec![0.0; c.cout * per_out * taps];
    for co in 0..c.cout {
        for ci in 0..per_out {
            for t in 0..taps {
                let src = if c.depthwise {
                    t * c.cout + co
                } else {
                    (t * c.cin + ci) * c.cout + co
                };
                w[(co * per_out + ci) * taps + t] = dense[src];
            }
        }
    }
    (w, [c.cout, per_out, c.k, c.k])
}

impl Exec for Recorder {
    type T = Value;

    fn conv(&mut self, c: &Conv, x: &Value) -> Value {
        let (input, w, b) = if let Some(q) = &c.int8 {
            self.qdq_operands(c, q, x)
        } else if c.winograd.is_some() {
            self.winograd_convs += 1;
            return self.value(x.name.clone(), c.cout, x.hw.map(|(h, w)| c.out_size(h, w)));
        } else {
            let (w, dims) = oihw(c);
            let w = self.floats("weight", &dims, &w);
            (x.name.clone(), w, self.floats("bias", &[c.cout], &c.bias))
        };
        let (k, s, d, p) = (c.k as i64, c.stride as i64, c.dilation as i64, c.pad as i64);
        let group = if c.depthwise { c.cout as i64 } else { 1 };
        let y = self.node(
            "Conv",
            &[&input, &w, &b],
            &[
                Attr::Ints("kernel_shape", &[k, k]),
                Attr::Ints("strides", &[s, s]),
                Attr::Ints("dilations", &[d, d]),
                Attr::Ints("pads", &[p, p, p, p]),
                Attr::Int("group", group),
            ],
        );
        let y = match c.act {
            Act::None => y,
            Act::Relu => self.node("Relu", &[&y], &[]),
            Act::Relu6 => {
                let lo = self.shared("zero", |r, k| r.scalar(k, 0.0));
                let hi = self.shared("six", |r, k| r.scalar(k, 6.0));
                self.node("Clip", &[&y, &lo, &hi], &[])
            }
        };
        self.value(y, c.cout, x.hw.map(|(h, w)| c.out_size(h, w)))
    }

    fn add(&mut self, a: Value, b: &Value) -> Value {
        let y = self.node("Add", &[&a.name, &b.name], &[]);
        self.value(y, a.channels, a.hw)
    }

    fn relu(&mut self, x: Value) -> Value {
        let y = self.node("Relu", &[&x.name], &[]);
        self.value(y, x.channels, x.hw)
    }

    fn pad(&mut self, x: &Value, p: usize) -> Value {
        let p = p as i64;
        // Pad (opset 11+): begins then ends of N, C, H, W.
        let pads = self.ints("pads", &[0, 0, p, p, 0, 0, p, p]);
        let y = self.node("Pad", &[&x.name, &pads], &[]);
        let grow = 2 * p as usize;
        self.value(y, x.channels, x.hw.map(|(h, w)| (h + grow, w + grow)))
    }

    fn max_pool_3x3_s2(&mut self, x: &Value) -> Value {
        let y = self.node(
            "MaxPool",
            &[&x.name],
            &[
                Attr::Ints("kernel_shape", &[3, 3]),
                Attr::Ints("strides", &[2, 2]),
                Attr::Ints("pads", &[1, 1, 1, 1]),
            ],
        );
        self.value(y, x.channels, x.hw.map(|(h, w)| ((h - 1) / 2 + 1, (w - 1) / 2 + 1)))
    }

    fn adaptive_avg_pool(&mut self, x: &Value, bins: usize) -> Value {
        if bins == 1 {
            let y = self.node("GlobalAveragePool", &[&x.name], &[]);
            return self.value(y, x.channels, Some((1, 1)));
        }
        // Uneven bins (PyTorch's floor/ceil edges) are no single AveragePool: pool each axis
        // by a constant matrix instead, P_h x X x P_w^T.
        let (h, w) =
            x.hw.expect("adaptive pooling needs a fixed input size (checked before export)");
        let ph = Self::pooling_matrix(h, bins);
        let pw = Self::pooling_matrix(w, bins);
        let mut pw_t = vec![0.0; w * bins];
        for b in 0..bins {
            for i in 0..w {
                pw_t[i * bins + b] = pw[b * w + i];
            }
        }
        let ph = self.floats("pool_rows", &[bins, h], &ph);
        let pw_t = self.floats("pool_cols", &[w, bins], &pw_t);
        let rows = self.node("MatMul", &[&ph, &x.name], &[]);
        let y = self.node("MatMul", &[&rows, &pw_t], &[]);
        self.value(y, x.channels, Some((bins, bins)))
    }

    fn resize_like(&mut self, x: &Value, like: &Value, align_corners: bool) -> Value {
        if x.hw.is_some() && x.hw == like.hw {
            return x.clone();
        }
        let s0 = self.shared("at0", |r, k| r.ints(k, &[0]));
        let s2 = self.shared("at2", |r, k| r.ints(k, &[2]));
        let s4 = self.shared("at4", |r, k| r.ints(k, &[4]));
        let x_shape = self.node("Shape", &[&x.name], &[]);
        let like_shape = self.node("Shape", &[&like.name], &[]);
        let nc = self.node("Slice", &[&x_shape, &s0, &s2], &[]);
        let hw = self.node("Slice", &[&like_shape, &s2, &s4], &[]);
        let sizes = self.node("Concat", &[&nc, &hw], &[Attr::Int("axis", 0)]);
        // PyTorch's align_corners = false is ONNX's half_pixel (edge taps clamp in both).
        let mode = if align_corners { "align_corners" } else { "half_pixel" };
        let y = self.node(
            "Resize",
            &[&x.name, "", "", &sizes],
            &[
                Attr::Str("mode", "linear"),
                Attr::Str("coordinate_transformation_mode", mode),
            ],
        );
        self.value(y, x.channels, like.hw)
    }

    fn concat(&mut self, parts: &[Value]) -> Value {
        let names: Vec<&str> = parts.iter().map(|p| p.name.as_str()).collect();
        let y = self.node("Concat", &names, &[Attr::Int("axis", 1)]);
        self.value(y, parts.iter().map(|p| p.channels).sum(), parts[0].hw)
    }

    fn position_attention(&mut self, q: &Value, k: &Value, v: &Value, x: &Value, gamma: f32) -> Value {
        // energy = Q^T K (N x HW x HW), softmax over keys, out = V att^T.
        let qf = self.flatten_spatial(q);
        let qt = self.transpose_last(&qf);
        let kf = self.flatten_spatial(k);
        let energy = self.node("MatMul", &[&qt, &kf], &[]);
        let att = self.node("Softmax", &[&energy], &[Attr::Int("axis", -1)]);
        let att_t = self.transpose_last(&att);
        let vf = self.flatten_spatial(v);
        let o = self.node("MatMul", &[&vf, &att_t], &[]);
        self.residual(&o, x, gamma)
    }

    fn channel_attention(&mut self, x: &Value, gamma: f32) -> Value {
        // energy = X X^T (N x C x C), softmax(max - energy), out = att X.
        let xf = self.flatten_spatial(x);
        let xt = self.transpose_last(&xf);
        let energy = self.node("MatMul", &[&xf, &xt], &[]);
        let max = self.node(
            "ReduceMax",
            &[&energy],
            &[Attr::Ints("axes", &[-1]), Attr::Int("keepdims", 1)],
        );
        let flipped = self.node("Sub", &[&max, &energy], &[]);
        let att = self.node("Softmax", &[&flipped], &[Attr::Int("axis", -1)]);
        let o = self.node("MatMul", &[&att, &xf], &[]);
        self.residual(&o, x, gamma)
    }

    fn memory_read(&mut self, m: &MemoryRead, f: Value) -> Value {
        // Cosine similarities and the weighted sum of items are 1x1 convolutions with the items
        // as weights; gamma is folded into the second.
        let norm = self.node(
            "ReduceL2",
            &[&f.name],
            &[Attr::Ints("axes", &[1]), Attr::Int("keepdims", 1)],
        );
        let eps = self.shared("eps", |r, k| r.scalar(k, 1e-12));
        let norm = self.node("Max", &[&norm, &eps], &[]);
        let unit = self.node("Div", &[&f.name, &norm], &[]);
        let pointwise = [Attr::Ints("kernel_shape", &[1, 1])];
        let read = match m.int8() {
            // The int8 read (see `memory_read::Int8Read`): the scores on the unit query's
            // codes; the exponentials exp(s - max) = softmax / its maximum, quantised; their
            // weighted sum of the items on those codes, divided by the codes' sum.
            Some((scores_q, weighted_q)) => {
                let (u, items) = self.qdq_input_and_weights(scores_q, &unit, (m.k, m.d, 1));
                let scores = self.node("Conv", &[&u, &items], &pointwise);
                let softmax = self.node("Softmax", &[&scores], &[Attr::Int("axis", 1)]);
                let channels = [Attr::Ints("axes", &[1]), Attr::Int("keepdims", 1)];
                let top = self.node("ReduceMax", &[&softmax], &channels);
                let exps = self.node("Div", &[&softmax, &top], &[]);
                let (e, items_t) = self.qdq_input_and_weights(weighted_q, &exps, (m.d, m.k, 1));
                let sum = self.node("Conv", &[&e, &items_t], &pointwise);
                let axis = self.shared("channel_axis", |r, k| r.ints(k, &[1]));
                let total = self.node("ReduceSum", &[&e, &axis], &[Attr::Int("keepdims", 1)]);
                self.node("Div", &[&sum, &total], &[])
            }
            None => {
                let items = self.floats("memory_items", &[m.k, m.d, 1, 1], &m.items);
                let scores = self.node("Conv", &[&unit, &items], &pointwise);
                let weights = self.node("Softmax", &[&scores], &[Attr::Int("axis", 1)]);
                let scaled: Vec<f32> = m.items_t.iter().map(|v| v * m.gamma).collect();
                let items_t = self.floats("memory_items_t", &[m.d, m.k, 1, 1], &scaled);
                self.node("Conv", &[&weights, &items_t], &pointwise)
            }
        };
        let base = if m.normalize_query { unit } else { f.name.clone() };
        let y = self.node("Add", &[&base, &read], &[]);
        self.value(y, f.channels, f.hw)
    }
}

fn value_info(name: &str, elem_type: i64, dims: &[Result<usize, &str>]) -> Message {
    // ValueInfoProto{name 1, type 2}, TypeProto{tensor_type 1}, Tensor{elem_type 1, shape 2},
    // TensorShapeProto{dim 1}, Dimension{dim_value 1, dim_param 2}.
    let mut shape = Message::new();
    for d in dims {
        let dim = match d {
            Ok(v) => Message::new().int(1, *v as i64),
            Err(p) => Message::new().string(2, p),
        };
        shape = shape.message(1, &dim);
    }
    let tensor = Message::new().int(1, elem_type).message(2, &shape);
    Message::new()
        .string(1, name)
        .message(2, &Message::new().message(1, &tensor))
}

impl FastModel {
    /// The network as an ONNX file (bytes): input `image` (N x 3 x H x W, float), output
    /// `logits` or `mask` (see [`OnnxOutput`]).
    pub fn to_onnx(&self, options: &OnnxOptions) -> Result<Vec<u8>, String> {
        if let (Some(what), None) = (self.needs_fixed_size(), options.size) {
            return Err(format!("{what} exports only at a fixed input size: give one"));
        }
        let mut r = Recorder {
            nodes: Vec::new(),
            initializers: Vec::new(),
            counter: 0,
            shared: Default::default(),
            winograd_convs: 0,
        };
        let input = "image";
        let mut x = r.value(input.to_string(), 3, options.size);
        if let Some((mean, std)) = options.normalize {
            let mean = r.floats("mean", &[1, 3, 1, 1], &mean);
            let inv: Vec<f32> = std.iter().map(|s| 1.0 / s).collect();
            let inv = r.floats("inv_std", &[1, 3, 1, 1], &inv);
            let centred = r.node("Sub", &[input, &mean], &[]);
            x.name = r.node("Mul", &[&centred, &inv], &[]);
        }
        let logits = self.run_logits(&mut r, &x);
        if r.winograd_convs > 0 {
            return Err(format!(
                "{} convolutions were compiled as Winograd (only their transformed weights are kept): \
                 compile with FastModel::compile_with(model, WinogradPolicy::Off) to export",
                r.winograd_convs
            ));
        }
        let batch = options.batch.ok_or("batch");
        let (h, w) = match options.size {
            Some((h, w)) => (Ok(h), Ok(w)),
            None => (Err("height"), Err("width")),
        };
        let output = match options.output {
            OnnxOutput::Logits => {
                r.node_named("Identity", &[&logits.name], &[], "logits");
                value_info("logits", FLOAT, &[batch, Ok(self.classes), h, w])
            }
            OnnxOutput::Mask => {
                let ids = r.node(
                    "ArgMax",
                    &[&logits.name],
                    &[Attr::Int("axis", 1), Attr::Int("keepdims", 0)],
                );
                r.node_named("Cast", &[&ids], &[Attr::Int("to", UINT8)], "mask");
                value_info("mask", UINT8, &[batch, h, w])
            }
        };
        // GraphProto: node 1, name 2, initializer 5, input 11, output 12.
        let mut graph = Message::new();
        for n in &r.nodes {
            graph = graph.message(1, n);
        }
        graph = graph.string(2, "memseg");
        for t in &r.initializers {
            graph = graph.message(5, t);
        }
        graph = graph
            .message(11, &value_info(input, FLOAT, &[batch, Ok(3), h, w]))
            .message(12, &output);
        let opset = Message::new().string(1, "").int(2, OPSET);
        let meta = |k: &str, v: &str| Message::new().string(1, k).string(2, v);
        let input_note = match options.normalize {
            Some(_) => "RGB, 0..255, normalised inside the graph",
            None => "RGB normalised as in training: (x - mean) / std per channel, x in 0..255",
        };
        // ModelProto: ir_version 1, producer_name 2, producer_version 3, doc_string 6, graph 7,
        // opset_import 8, metadata_props 14 (StringStringEntryProto: key 1, value 2).
        let model = Message::new()
            .int(1, IR_VERSION)
            .string(2, "memseg")
            .string(3, env!("CARGO_PKG_VERSION"))
            .string(6, "memseg segmentation network (memory items baked in)")
            .message(7, &graph)
            .message(8, &opset)
            .message(14, &meta("classes", &self.classes.to_string()))
            .message(14, &meta("input", input_note));
        let model = options
            .metadata
            .iter()
            .fold(model, |m, (k, v)| m.message(14, &meta(k, v)));
        Ok(model.0)
    }
}
