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
    uint pad_mode;   // mirrors the PAD_MODE specialisation constant
    uint act;        // epilogue activation
    uint pro_act;    // mirrors PROLOGUE - 1
    uint flags;
    uint groups;
    uint cout_total_w; // columns of the weight matrix (= groups * cout_g)
    float slope;     // LeakyReLU slope of the epilogue
    float pro_slope; // LeakyReLU slope of the prologue
    uint cb;         // input channels per shared-memory stage (conv2d)
    uint co_base;    // first output channel (in the group) of a conv2d_fast dispatch
    uint g0;         // first group of a conv2d_fast dispatch (gl_WorkGroupID.z = g - g0)
    uint blk_cols;   // conv2d_fast WEIGHTS_UBO: columns of a weight block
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

// Specialisation constants shared by both convolution shaders (ids 1 and 2;
// id 0 is each shader's channel tile). They remove the per-tap branches of
// the padding mode and the prologue from the inner loops.
layout(constant_id = 1) const uint PAD_MODE_SPEC = 0u;  // PAD_ZERO / PAD_REPLICATE / PAD_REFLECT
layout(constant_id = 2) const uint PROLOGUE_SPEC = 0u;  // 0 none, else 1 + activation code
// Read through globals initialised in main (see SPEC_LOCALS in common.glsl).
uint PAD_MODE;
uint PROLOGUE;
#define CONV_SPEC_INIT() { PAD_MODE = PAD_MODE_SPEC; PROLOGUE = PROLOGUE_SPEC; }

// Resolves a tap at (iy, ix) to an element offset inside a channel plane and a
// validity factor (0 for a zero-padded tap), branch-free for zero padding.
uint tap_offset(int iy, int ix, out float valid) {
    int h = int(p.hin), w = int(p.win);
    if (PAD_MODE == PAD_ZERO) {
        bool inside = iy >= 0 && iy < h && ix >= 0 && ix < w;
        valid = inside ? 1.0 : 0.0;
        return uint(clamp(iy, 0, h - 1) * w + clamp(ix, 0, w - 1));
    }
    valid = 1.0;
    if (PAD_MODE == PAD_REFLECT) {
        iy = iy < 0 ? -iy : (iy >= h ? 2 * h - 2 - iy : iy);
        ix = ix < 0 ? -ix : (ix >= w ? 2 * w - 2 - ix : ix);
    }
    return uint(clamp(iy, 0, h - 1) * w + clamp(ix, 0, w - 1));
}

// The prologue applied to a loaded input value of channel c (all groups).
float prologue(float v, uint c) {
    if (PROLOGUE == 0u) return v;
    uint cin = p.cin_g * p.groups;
    return activate(v * pro[c] + pro[cin + c], PROLOGUE - 1u, p.pro_slope);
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
