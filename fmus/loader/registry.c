/* bipcons FMU loaders: the registry of live instances, included by loader.c (FMI 2.0) and
   loader3.c (FMI 3.0) after each has defined its Inst (only pointers to it are kept here).
   The caller holds its ``lock`` around every use. */

/* registry: live instances in a hash set keyed by the handle (looked up on every call: one
   probe or two, whatever the number of instances; a linear scan cost O(instances) per call,
   1100 instructions per FMU-step at 401 instances), freed ones in a list (kept for the
   message, scanned only for a handle that is not live; never released, so a freed handle
   never aliases a new instance) */
static Inst **live = NULL, **dead = NULL;       /* live: open addressing, NULL = empty slot */
static size_t n_live = 0, cap_live = 0, n_dead = 0, cap_dead = 0;

static int push(Inst ***arr, size_t *n, size_t *cap, Inst *x) {
    if (*n == *cap) {
        size_t c = *cap ? 2 * *cap : 16;
        Inst **a = realloc(*arr, c * sizeof *a);
        if (!a) return -1;
        *arr = a;
        *cap = c;
    }
    (*arr)[(*n)++] = x;
    return 0;
}

/* the home slot of a handle in a table of ``cap`` slots (a power of two) */
static size_t slot_of(const void *p, size_t cap) {
    uint64_t h = (uint64_t)(uintptr_t)p * UINT64_C(0x9E3779B97F4A7C15);   /* Fibonacci hashing */
    return (size_t)(h >> 32) & (cap - 1);
}

/* the slot holding ``c``, or the empty slot where the probe for it ended */
static size_t live_slot(const void *c) {
    size_t i = slot_of(c, cap_live);
    while (live[i] && (const void *)live[i] != c) i = (i + 1) & (cap_live - 1);
    return i;
}

/* add ``in`` (the table at most half full: grown and rehashed first); 0 or -1 (out of memory) */
static int live_add(Inst *in) {
    if (2 * (n_live + 1) > cap_live) {
        size_t cap = cap_live ? 2 * cap_live : 64;
        Inst **old = live, **a = calloc(cap, sizeof *a);
        size_t old_cap = cap_live;
        if (!a) return -1;
        live = a;
        cap_live = cap;
        for (size_t i = 0; i < old_cap; i++)
            if (old[i]) live[live_slot(old[i])] = old[i];
        free(old);
    }
    live[live_slot(in)] = in;
    n_live++;
    return 0;
}

/* the live instance ``c`` removed from the set (NULL: not live); the entries after it in its
   probe run are moved back so that every later probe still finds them (no tombstones) */
static Inst *live_remove(const void *c) {
    if (!cap_live) return NULL;
    size_t i = live_slot(c);
    Inst *in = live[i];
    if (!in) return NULL;
    live[i] = NULL;
    n_live--;
    for (size_t j = (i + 1) & (cap_live - 1); live[j]; j = (j + 1) & (cap_live - 1)) {
        size_t home = slot_of(live[j], cap_live);
        /* live[j] may stay iff its home lies cyclically in (i, j] */
        if (i <= j ? (i < home && home <= j) : (i < home || home <= j)) continue;
        live[i] = live[j];
        live[j] = NULL;
        i = j;
    }
    return in;
}
