// Shared parts of conv2d.comp and dwconv2d.comp: the push block, input
// gather with padding and the optional prologue, and the fused epilogue.
//
// Tensors are [C, H, W] (batch 1). An input/output/residual can be a channel
// slice [offset, offset + n) of a larger tensor with `*_ctotal` channels, so
// producers write concatenations in place.

#define PAD_ZERO 0u
#define PAD_REPLICATE 1u
#define PAD_REFLECT 2u

#define ACT_NONE 0u
#define ACT_RELU 1u
#define ACT_LEAKY 2u

#define F_BIAS 1u
#define F_RESIDUAL 2u
#define F_PROLOGUE 4u

layout(push_constant) uniform Push {
    uint cin_g;      // input channels per group
    uint hin;
    uint win;
    uint in_coff;    // channel offset of the input slice
    uint cout_g;     // output channels per group
    uint hout;
    uint wout;
    uint out_coff;   // channel offset of the output slice
    uint res_coff;   // channel offset of the residual slice
    uint kh;
    uint kw;
    uint stride;
    uint pad_t;
    uint pad_l;
    uint pad_mode;
    uint act;        // epilogue activation
    uint pro_act;    // prologue activation
    uint flags;
    uint groups;
    uint cout_total_w; // columns of the weight matrix (= groups * cout_g)
    float slope;     // LeakyReLU slope of the epilogue
    float pro_slope; // LeakyReLU slope of the prologue
    uint _pad0;
    uint _pad1;
} p;

layout(std430, binding = 0) readonly buffer In { STORE_T x[]; };
layout(std430, binding = 1) readonly buffer Wt { STORE_T w[]; };
layout(std430, binding = 2) readonly buffer Bias { float bias[]; };
layout(std430, binding = 3) readonly buffer Pro { float pro[]; };   // [scale(cin) | shift(cin)]
layout(std430, binding = 4) readonly buffer Res { STORE_T res[]; };
layout(std430, binding = 5) writeonly buffer Out { STORE_T y[]; };

float activate(float v, uint a, float slope) {
    if (a == ACT_RELU) return max(v, 0.0);
    if (a == ACT_LEAKY) return v >= 0.0 ? v : v * slope;
    return v;
}

// Index along one axis after padding; returns -1 for a zero-padded tap.
int pad_index(int i, uint n) {
    if (i >= 0 && i < int(n)) return i;
    if (p.pad_mode == PAD_ZERO) return -1;
    if (p.pad_mode == PAD_REPLICATE) return clamp(i, 0, int(n) - 1);
    // reflect without repeating the edge: -1 -> 1, n -> n - 2
    int r = i < 0 ? -i : 2 * int(n) - 2 - i;
    return clamp(r, 0, int(n) - 1);
}

// Input value of channel c (relative to the input slice, all groups) at (iy, ix).
float load_in(uint c, int iy, int ix) {
    int y = pad_index(iy, p.hin);
    int xx = pad_index(ix, p.win);
    if (y < 0 || xx < 0) return 0.0;
    float v = float(x[(p.in_coff + c) * p.hin * p.win + uint(y) * p.win + uint(xx)]);
    if ((p.flags & F_PROLOGUE) != 0u) {
        uint cin = p.cin_g * p.groups;
        v = activate(v * pro[c] + pro[cin + c], p.pro_act, p.pro_slope);
    }
    return v;
}

// y = act(acc + bias + residual) for output channel co (all groups) at pixel pix.
void store_out(uint co, uint pix, float acc) {
    float v = acc;
    if ((p.flags & F_BIAS) != 0u) v += bias[co];
    uint P = p.hout * p.wout;
    if ((p.flags & F_RESIDUAL) != 0u) v += float(res[(p.res_coff + co) * P + pix]);
    v = activate(v, p.act, p.slope);
    y[(p.out_coff + co) * P + pix] = STORE_T(v);
}
