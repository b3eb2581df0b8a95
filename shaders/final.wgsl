// The final linear layer plus the last observed frame, written in the output layout.
//
//   out[b][node][t] = sum_f h[node * batch + b][f] * w[t][f] + bias[t] + x[b][node][input_n - 1]
//   h is the node-major activation (rows = nodes * batch, feat), w is nn.Linear's (seq_len, feat)
//   weight, x the (batch, nodes, input_n) input; out is (batch, nodes, seq_len).
//
// Bindings (group 0): 0 h, 1 w, 2 bias, 3 input (read), 4 out (read_write), 5 params (uniform).
// Workgroup: 16 x 16 threads, one output each: a tile of 16 rows x 16 frames, with the feature
// axis walked in slices of 16 staged in workgroup memory (rows padded to 17 against bank
// conflicts). Dispatch: (ceil(seq_len / 16), ceil(rows / 16), 1); out-of-range threads load
// zeros and store nothing.

struct Params {
    rows: u32,
    seq_len: u32,
    feat: u32,
    batch: u32,
    nodes: u32,
    input_n: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read> h: array<f32>;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read> input: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<uniform> p: Params;

const T: u32 = 16u;
const LD: u32 = 17u;

var<workgroup> h_tile: array<f32, 272>; // [row][kk]
var<workgroup> w_tile: array<f32, 272>; // [t][kk]

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let row = wid.y * T + lid.y;
    let t = wid.x * T + lid.x;
    // Rows and frames this thread stages (its own row for h, frame row0 + y for w).
    let stage_t = wid.x * T + lid.y;
    var acc = 0.0;
    for (var k0 = 0u; k0 < p.feat; k0 = k0 + T) {
        let gk = k0 + lid.x;
        var hv = 0.0;
        if (row < p.rows && gk < p.feat) {
            hv = h[row * p.feat + gk];
        }
        h_tile[lid.y * LD + lid.x] = hv;
        var wv = 0.0;
        if (stage_t < p.seq_len && gk < p.feat) {
            wv = w[stage_t * p.feat + gk];
        }
        w_tile[lid.y * LD + lid.x] = wv;
        workgroupBarrier();
        for (var kk = 0u; kk < T; kk = kk + 1u) {
            acc = fma(h_tile[lid.y * LD + kk], w_tile[lid.x * LD + kk], acc);
        }
        workgroupBarrier();
    }
    if (row < p.rows && t < p.seq_len) {
        let node = row / p.batch;
        let b = row % p.batch;
        let seq = b * p.nodes + node;
        let last = input[seq * p.input_n + p.input_n - 1u];
        out[seq * p.seq_len + t] = acc + bias[t] + last;
    }
}
