#version 450
// Fusion planning, pass 2 of 3: exclusive scan of the block sums (one
// workgroup), the totals, and the tile count with its indirect dispatch
// arguments. Tile t takes the voxels whose first row lies in
// [t * tile_rows, (t + 1) * tile_rows); tile_rows = 8 * RB - max_views, so a
// tile never holds more than 8 * RB rows.

#include "wg.glsl"
#include "scan.glsl"

layout(std430, binding = 0) readonly buffer Count { uint count[]; };
layout(std430, binding = 1) readonly buffer Blocks { uint blocks[]; };
layout(std430, binding = 2) writeonly buffer Offsets { uint offsets[]; }; // [2 * NB]
layout(std430, binding = 3) writeonly buffer Meta { uint meta[]; };       // voxels with rows, rows, tiles
layout(std430, binding = 4) writeonly buffer Args { uint args[]; };
layout(std430, binding = 5) writeonly buffer Starts { uint starts[]; };  // row start per listed voxel

layout(push_constant) uniform Push {
    uint count_index;
    uint cap;
    uint nb;
    uint tile_rows;
    uint chunk_tiles;  // tiles per dispatch of fusion_tile (one command per chunk)
    uint chunks;
} p;

// Per invocation (rows, voxels with rows) of its run of blocks.
WG_SCAN(uvec2, uvec2(0u), red)

void main() {
    uint l = gl_LocalInvocationID.x;
    uint n = min(count[p.count_index], p.cap);
    uint wg = wg_size();
    uint nblocks = (n + 255u) / 256u; // the planning blocks of 256 voxels
    uint per = (nblocks + wg - 1u) / wg;
    uint b0 = min(l * per, nblocks), b1 = min(b0 + per, nblocks);
    uint r = 0u, v = 0u;
    for (uint b = b0; b < b1; b++) {
        r += blocks[b];
        v += blocks[p.nb + b];
    }
    uvec2 incl = red_inclusive(uvec2(r, v));
    if (l == wg - 1u) {
        // The last invocation's inclusive sums are the totals.
        uint ar = incl.x, av = incl.y;
        uint tiles = (ar + p.tile_rows - 1u) / p.tile_rows;
        meta[0] = av;
        meta[1] = ar;
        meta[2] = tiles;
        // Chunk c runs tiles [c * chunk_tiles, (c + 1) * chunk_tiles); the
        // first chunk always gets a workgroup, empty later ones none.
        for (uint c = 0u; c < p.chunks; ++c) {
            uint t0 = c * p.chunk_tiles;
            uint nt = min(tiles - min(tiles, t0), p.chunk_tiles);
            args[3u * c] = c == 0u ? max(nt, 1u) : nt;
            args[3u * c + 1u] = 1u;
            args[3u * c + 2u] = 1u;
        }
        starts[av] = ar; // sentinel: the end of the last voxel's rows
    }
    uvec2 excl = incl - uvec2(r, v);
    r = excl.x;
    v = excl.y;
    for (uint b = b0; b < b1; b++) {
        offsets[b] = r;
        offsets[p.nb + b] = v;
        r += blocks[b];
        v += blocks[p.nb + b];
    }
}
