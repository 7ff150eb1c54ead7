// Shared definitions of the marching-cubes shaders (engine/src/mesh/).
//
// Grid points are numbered lin = (x * ny + y) * nz + z (x slowest, as the
// dense volume T[x, y, z] in C order). Corner c of a cell sits at offset
// (c & 1, (c >> 1) & 1, (c >> 2) & 1); edge e runs along axis a = e >> 2 and
// k = e & 3 gives the offsets on the two other axes (see mesh/tables.rs).
//
// The per-point code word written by mc_classify:
//   bits  0..3   vertex edges owned by the point (axis x, y, z)
//   bits  3..11  cell case (bit c = corner c inside, T < 0), 0 if not processed
//   bits 11..16  number of emitted triangles of the cell
//   bits 16..24  finite mask of the cell's 8 corners
//   bit  24      the cell has Lewiner's interior vertex (owned by the point,
//                after its edge vertices; the cell's triangles are then the
//                table's fan around it, one per intersected edge)
//   bit  25      Lewiner emits nothing in the cell (case 13)
//   bits 26..32  cells with an ambiguous face: the faces Lewiner joins
//                (bit i = the i-th ambiguous face), which select the case's
//                variant in the table
// Case table (CaseTable::gpu_words): MC_WORDS_PER_CASE words per case: word
// 0 count | edges << 8, words 1.. classic triangles, word MC_LEWINER_WORD
// the Lewiner data, word MC_VARIANT_WORD the first variant (or ~0); then
// MC_WORDS_PER_VARIANT words per variant: word 0 plain count | interior
// count << 8, words 1.. plain triangles, words 6.. interior triangles
// (edge 12 = the centre).
#include "common.glsl"

#define MC_WORDS_PER_CASE 16u
#define MC_LEWINER_WORD 8u
#define MC_VARIANT_WORD 9u
#define MC_WORDS_PER_VARIANT 12u
#define MC_INTERIOR (1u << 24)
#define MC_EMPTY (1u << 25)
#define MC_JOINED_SHIFT 26u

// scikit-image's FLT_EPSILON (np.spacing(1.0)).
const float MC_EPS = 2.220446049250313e-16;
// Corner A of Lewiner's face test per face 2 * axis + side
// (tables::face_a_corner).
const uint MC_FACE_A[6] = uint[6](0u, 1u, 0u, 6u, 2u, 4u);
// Our corner numbers in Lewiner's corner order (tables::LEWINER_CORNER).
const uint MC_LEWINER_CORNER[8] = uint[8](0u, 4u, 6u, 2u, 1u, 5u, 7u, 3u);

// Not NaN (compared on the bits, immune to fast-math folding of isnan).
bool mc_finite(float v) {
    return (floatBitsToUint(v) & 0x7fffffffu) <= 0x7f800000u;
}

// Corner inside the surface: -T > 0 (NaN is outside).
bool mc_inside(float t) {
    return -t > 0.0;
}

uint mc_other0(uint a) { return a == 0u ? 1u : 0u; }
uint mc_other1(uint a) { return a == 2u ? 1u : 2u; }

// Low corner of edge e.
uint mc_edge_lo(uint e) {
    uint a = e >> 2;
    uint k = e & 3u;
    return ((k & 1u) << mc_other0(a)) | (((k >> 1) & 1u) << mc_other1(a));
}

// Linear workgroup index of a 2D grid of workgroups.
uint mc_group() {
    return gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
}

uint mc_active(uint code) {
    return ((code & 7u) != 0u || ((code >> 11) & 31u) != 0u) ? 1u : 0u;
}
uint mc_nverts(uint code) { return uint(bitCount(code & 7u)) + ((code >> 24) & 1u); }
uint mc_ntris(uint code) { return (code >> 11) & 31u; }

// Lewiner's face test (tables::face_test) on face f of corner values v = -T:
// positive: the inside corners are joined across the face (saddle >= 0, a
// degenerate |A*C - B*D| < eps counts as joined); otherwise the outside
// ones are (degenerate: not). A NaN corner gives false.
bool mc_face_test(float v[8], uint f, bool positive) {
    uint ax = f >> 1;
    uint a = MC_FACE_A[f];
    uint c = a ^ (1u << mc_other0(ax)) ^ (1u << mc_other1(ax));
    uint b = a ^ (1u << mc_other0(ax));
    uint d = c ^ (1u << mc_other0(ax));
    float va = v[a];
    float vb = v[b];
    float vc = v[c];
    float vd = v[d];
    if (!(mc_finite(va) && mc_finite(vb) && mc_finite(vc) && mc_finite(vd))) {
        return false;
    }
    precise float x = va * vc - vb * vd;
    if (x > -MC_EPS && x < MC_EPS) {
        return positive;
    }
    precise float s = (positive ? va : -va) * x;
    return s >= 0.0;
}

// Lewiner's interior test of case 6 (tables::case6_interior_test), with
// the effect of scikit-image's double-precision eps at exact ties.
bool mc_case6_interior(float v[8], uint start, uint axis, bool minority_inside) {
    uint e = start ^ (1u << axis);
    precise float d = v[start] - v[e];
    precise float t = v[start] / (d + MC_EPS);
    bool perturbed = abs(d) < 2.0;
    uint p = mc_other0(axis);
    uint q = mc_other1(axis);
    uint count = 0u;
    for (uint m = 1u; m < 4u; m++) {
        uint s2 = start ^ ((m & 1u) << p) ^ ((m >> 1) << q);
        uint e2 = s2 ^ (1u << axis);
        precise float val = v[s2] + (v[e2] - v[s2]) * t;
        precise float tie = (v[e2] - v[s2]) * v[start];
        bool nonneg = (perturbed && val == 0.0) ? tie <= 0.0 : val >= 0.0;
        if (nonneg) {
            count++;
        }
    }
    return count <= 1u ? minority_inside : !minority_inside;
}

// Lewiner's interior test of case 4 (tables::case4_interior_test): true for
// 4.1, false for the tube 4.2.
bool mc_case4_interior(float v[8], bool positive) {
    float v0 = v[MC_LEWINER_CORNER[0]];
    float v1 = v[MC_LEWINER_CORNER[1]];
    float v2 = v[MC_LEWINER_CORNER[2]];
    float v3 = v[MC_LEWINER_CORNER[3]];
    float v4 = v[MC_LEWINER_CORNER[4]];
    float v5 = v[MC_LEWINER_CORNER[5]];
    float v6 = v[MC_LEWINER_CORNER[6]];
    float v7 = v[MC_LEWINER_CORNER[7]];
    // A NaN corner makes every value below NaN: scikit-image then returns
    // the positive branch.
    bool finite = true;
    for (uint k = 0u; k < 8u; k++) {
        finite = finite && mc_finite(v[k]);
    }
    if (!finite) {
        return positive;
    }
    precise float a = (v4 - v0) * (v6 - v2) - (v7 - v3) * (v5 - v1);
    precise float b = v2 * (v4 - v0) + v0 * (v6 - v2) - v1 * (v7 - v3) - v3 * (v5 - v1);
    precise float t = -b / (2.0 * a + MC_EPS);
    if (t < 0.0 || t > 1.0) {
        return positive;
    }
    precise float at = v0 + (v4 - v0) * t;
    precise float bt = v3 + (v7 - v3) * t;
    precise float ct = v2 + (v6 - v2) * t;
    precise float dt = v1 + (v5 - v1) * t;
    uint test = (at >= 0.0 ? 1u : 0u) | (bt >= 0.0 ? 2u : 0u) | (ct >= 0.0 ? 4u : 0u) | (dt >= 0.0 ? 8u : 0u);
    precise float x = at * ct - bt * dt;
    if (test == 5u) {
        return x < MC_EPS && positive;
    }
    if (test == 10u) {
        return x >= MC_EPS && positive;
    }
    if (test == 7u || test == 11u || test == 13u || test == 14u || test == 15u) {
        return !positive;
    }
    return positive;
}

bool mc_opposite(uint m) {
    return (m & 3u) == 3u || (m & 12u) == 12u || (m & 48u) == 48u;
}

// Case 13 from the joined faces (tables::case13_tiling): 0 plain,
// 1 interior vertex, 2 empty.
uint mc_case13(uint cs, uint j) {
    uint n = uint(bitCount(j));
    if (n == 2u) {
        return mc_opposite(j) ? 2u : 1u;
    }
    if (n == 4u) {
        return mc_opposite(~j & 63u) ? 2u : 1u;
    }
    if (n == 3u) {
        if (mc_opposite(j)) {
            return 2u;
        }
        uint corner = ((j >> 1) & 1u) | (((j >> 3) & 1u) << 1) | (((j >> 5) & 1u) << 2);
        return ((cs >> corner) & 1u) != 0u ? 1u : 0u;
    }
    return 0u;
}

// Lewiner's face tests on all 6 faces at once: bit f of .x = the test with
// positive sign (inside joined), of .y = with negative sign (outside
// joined); see mc_face_test. Computed once: lavapipe would run every branch.
uvec2 mc_face_masks(float v[8]) {
    uint pm = 0u;
    uint nm = 0u;
    for (uint f = 0u; f < 6u; f++) {
        if (mc_face_test(v, f, true)) {
            pm |= 1u << f;
        }
        if (mc_face_test(v, f, false)) {
            nm |= 1u << f;
        }
    }
    return uvec2(pm, nm);
}

// Compresses a face mask to the ambiguous faces amb (bit i = i-th one;
// tables::compress_joined).
uint mc_compress(uint m, uint amb) {
    uint j = 0u;
    uint i = 0u;
    for (uint f = 0u; f < 6u; f++) {
        if (((amb >> f) & 1u) != 0u) {
            j |= ((m >> f) & 1u) << i;
            i++;
        }
    }
    return j;
}

// First word of a cell's variant entry (vw = its case's MC_VARIANT_WORD);
// the shaders with the table pick their triangles with it (mc_triangles).
uint mc_variant_base(uint c, uint vw) {
    return 256u * MC_WORDS_PER_CASE + (vw + (c >> MC_JOINED_SHIFT)) * MC_WORDS_PER_VARIANT;
}

// Lewiner's decisions for a processed cell (tables::lewiner_tiling,
// tables::lewiner_joined, tables::case4_tunnel): .x the tiling class (0
// plain, 1 interior vertex, needing all corners finite, 2 empty), .y the
// variant (compressed joined faces; case 4: 1 for the tube). w = word
// MC_LEWINER_WORD of the case's table entry.
uint mc_lewiner_kind(uint w) { return w & 7u; }

uvec2 mc_lewiner(uint cs, uint fin, float v[8], uint w) {
    uint kind = mc_lewiner_kind(w);
    bool minority = ((w >> 3) & 1u) != 0u;
    uint amb = (w >> 9) & 63u;
    uvec2 fm = mc_face_masks(v);
    uint mm = (minority ? fm.x : fm.y) & amb;
    uint t = 0u;
    if (kind == 1u) {
        if (mm == 0u && !mc_case6_interior(v, (w >> 4) & 7u, (w >> 7) & 3u, minority)) {
            t = 1u;
        }
    } else if (kind == 2u) {
        t = bitCount(mm) == 2 ? 1u : 0u;
    } else if (kind == 3u) {
        t = bitCount(fm.x & amb) == 1 ? 1u : 0u;
    } else if (kind == 4u) {
        t = mc_case13(cs, fm.x & amb);
    }
    if (t == 1u && fin != 255u) {
        t = 0u;
    }
    bool positive = bitCount(cs) <= 4;
    uint j = mc_compress(positive ? fm.x : ~fm.y & 63u, amb);
    // Case 4: the tube 4.2; case 10 (opposite ambiguous faces) with both
    // faces separated: the tube 10.1.2 (variant 4), by case 4's test.
    bool c10 = kind == 3u && (amb == 3u || amb == 12u || amb == 48u) && (fm.x & amb) == 0u;
    bool interior4 = mc_case4_interior(v, kind == 5u ? bitCount(cs) < 4 : true);
    if (kind == 5u) {
        j = interior4 ? 0u : 1u;
    } else if (c10 && !interior4) {
        j = 4u;
    }
    return uvec2(t, j);
}
