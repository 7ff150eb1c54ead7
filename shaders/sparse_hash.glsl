// Open-addressing hash table with linear probing over u32 keys. Slot s holds
// table[2s] = key (SP_EMPTY when free) and table[2s + 1] = value. The slot
// count is a power of two (mask = slots - 1). A probe sequence is at most
// SP_MAX_PROBES long: an insert that finds no free slot within it reports
// SP_OVERFLOW (the host turns that into Error::Budget), and a lookup stops
// there too, so both agree on what the table holds.
//
// Include after declaring `uint table[]` (read-write for SP_HASH_INSERT,
// readonly otherwise) and sparse_common.glsl.

#define SP_MAX_PROBES 512u
#define SP_INSERTED 0u
#define SP_DUPLICATE 1u
#define SP_OVERFLOW 2u

#ifdef SP_HASH_INSERT
// Claims a slot for key; on SP_INSERTED `slot` is the claimed slot, whose
// value word the caller writes (readers see it after a barrier).
uint sp_claim(uint key, uint mask, out uint slot) {
    uint s = sp_hash(key) & mask;
    uint probes = min(mask + 1u, SP_MAX_PROBES);
    slot = 0u;
    for (uint q = 0u; q < probes; ++q) {
        uint prev = atomicCompSwap(table[2u * s], SP_EMPTY, key);
        if (prev == SP_EMPTY) {
            slot = s;
            return SP_INSERTED;
        }
        if (prev == key) {
            return SP_DUPLICATE;
        }
        s = (s + 1u) & mask;
    }
    return SP_OVERFLOW;
}

uint sp_insert(uint key, uint value, uint mask) {
    uint s;
    uint r = sp_claim(key, mask, s);
    if (r == SP_INSERTED) {
        table[2u * s + 1u] = value;
    }
    return r;
}
#else
uint sp_lookup(uint key, uint mask) {
    uint s = sp_hash(key) & mask;
    uint probes = min(mask + 1u, SP_MAX_PROBES);
    for (uint q = 0u; q < probes; ++q) {
        uint k = table[2u * s];
        if (k == key) {
            return table[2u * s + 1u];
        }
        if (k == SP_EMPTY) {
            return SP_NONE;
        }
        s = (s + 1u) & mask;
    }
    return SP_NONE;
}
#endif
