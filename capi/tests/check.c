/* Runs the recorded tick sequence through libp2m_capi and checks every command bit for bit
 * against the Rust core's (fixtures/capi/expected.bin, recorded by `cargo run -p
 * p2m-fixtures`). Usage:
 *   check MODEL.p2mm TICKS.bin EXPECTED.bin [RANGE_MODEL.p2mm]
 *     block matching; a range-flow policy, if given, must be refused with P2M_ERR_LAYOUT
 *     (block matching gives no change of range);
 *   check --int8 MODEL.p2mm FLOW.p2mm TICKS.bin EXPECTED.bin [OTHER_FLOW.p2mm]
 *     the int8 flow network (fixtures/capi/expected_range.bin: the range-flow policy behind
 *     the range-flow network); MODEL behind OTHER_FLOW must be refused with P2M_ERR_LAYOUT;
 *   check --assoc MODEL.p2mm TICKS.bin EXPECTED.bin [--rigid | --named NAME]
 *     motion by association, for a policy of either layout (fixtures/capi/expected_assoc.bin:
 *     the range-flow policy; expected_assoc_paper.bin: the paper-layout one), with --rigid
 *     each compact surface moved as one body (expected_assoc_rigid.bin), or with --named the
 *     flow stage by name (expected_assoc_rigid7.bin: --named association-rigid-7);
 *   check --flow-stage MODEL.p2mm...
 *     prints the flow stage each file declares (p2m_model_flow_stage), "(none)", or
 *     "refused (P2M_ERR_MODEL)"; a NULL model must be refused with P2M_ERR_NULL. */
#define _DEFAULT_SOURCE /* mmap's MAP_ANONYMOUS under -std=c11 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>

#include "p2m.h"

_Static_assert(sizeof(p2m_batch) == 40 + 2 * sizeof(void *), "p2m_batch layout");
_Static_assert(sizeof(p2m_state) == 48, "p2m_state layout");
_Static_assert(sizeof(p2m_command) == 16, "p2m_command layout");
_Static_assert(_Alignof(p2m_pipeline) == P2M_PIPELINE_ALIGN, "p2m_pipeline alignment");
_Static_assert(_Alignof(p2m_pipeline_int8) == P2M_PIPELINE_ALIGN, "p2m_pipeline_int8 alignment");
_Static_assert(_Alignof(p2m_pipeline_assoc) == P2M_PIPELINE_ALIGN, "p2m_pipeline_assoc alignment");

static p2m_pipeline pipeline;

static unsigned char *slurp(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) { perror(path); exit(2); }
    fseek(f, 0, SEEK_END);
    *len = (size_t)ftell(f);
    fseek(f, 0, SEEK_SET);
    unsigned char *b = malloc(*len ? *len : 1);
    if (fread(b, 1, *len, f) != *len) { perror(path); exit(2); }
    fclose(f);
    return b;
}

static size_t at;
static void take(const unsigned char *b, size_t len, void *dst, size_t n) {
    if (at + n > len) { fprintf(stderr, "ticks file truncated at %zu\n", at); exit(2); }
    memcpy(dst, b + at, n);
    at += n;
}

typedef int32_t (*tick_fn)(void *p, int64_t now_us, const p2m_batch *b, size_t n, const p2m_state *s,
                           const float goal[3], p2m_command *out);
static int32_t tick_block(void *p, int64_t now, const p2m_batch *b, size_t n, const p2m_state *s,
                          const float g[3], p2m_command *o) {
    return p2m_pipeline_tick((p2m_pipeline *)p, now, b, n, s, g, o);
}
static int32_t tick_int8(void *p, int64_t now, const p2m_batch *b, size_t n, const p2m_state *s,
                         const float g[3], p2m_command *o) {
    return p2m_pipeline_int8_tick((p2m_pipeline_int8 *)p, now, b, n, s, g, o);
}

static int32_t tick_assoc(void *p, int64_t now, const p2m_batch *b, size_t n, const p2m_state *s,
                          const float g[3], p2m_command *o) {
    return p2m_pipeline_assoc_tick((p2m_pipeline_assoc *)p, now, b, n, s, g, o);
}

/* Replays the ticks file through `tick` on `p` and compares every command with the
 * expected file's, bit for bit; prints a summary line. */
static int replay(const char *what, tick_fn tick, void *p, const unsigned char *ticks, size_t tlen,
                  const unsigned char *expected, size_t elen) {
    p2m_command cmd;
    size_t n_ticks = elen / sizeof(p2m_command), mismatches = 0, policy = 0;
    at = 0;
    for (size_t k = 0; k < n_ticks; k++) {
        int64_t now;
        p2m_state st;
        float goal[3];
        uint32_t n;
        take(ticks, tlen, &now, 8);
        take(ticks, tlen, &st.time_us, 8);
        take(ticks, tlen, st.position_m, 12);
        take(ticks, tlen, st.velocity_m_s, 12);
        take(ticks, tlen, st.attitude_wxyz, 16);
        take(ticks, tlen, goal, 12);
        take(ticks, tlen, &n, 4);
        float *pts = malloc(12 * (size_t)(n ? n : 1));
        take(ticks, tlen, pts, 12 * (size_t)n);
        p2m_batch b = {now, {st.position_m[0], st.position_m[1], st.position_m[2]},
                       {st.attitude_wxyz[0], st.attitude_wxyz[1], st.attitude_wxyz[2], st.attitude_wxyz[3]}, pts, n};
        if (tick(p, now, &b, 1, &st, goal, &cmd) != 0) { fprintf(stderr, "%s: tick %zu failed\n", what, k); return 1; }
        free(pts);
        p2m_command want;
        memcpy(&want, expected + k * sizeof want, sizeof want);
        if (memcmp(&cmd, &want, sizeof cmd) != 0) {
            if (mismatches++ < 5)
                fprintf(stderr, "%s: tick %zu: got (%.9g %.9g %.9g) flags %u, want (%.9g %.9g %.9g) flags %u\n", what,
                        k, cmd.accel_m_s2[0], cmd.accel_m_s2[1], cmd.accel_m_s2[2], cmd.flags, want.accel_m_s2[0],
                        want.accel_m_s2[1], want.accel_m_s2[2], want.flags);
        }
        policy += (cmd.flags & P2M_FLAG_POLICY_COMMAND) != 0;
    }
    if (at != tlen) { fprintf(stderr, "ticks file has %zu trailing bytes\n", tlen - at); return 1; }
    printf("%s: %zu ticks, %zu policy commands, %zu mismatches\n", what, n_ticks, policy, mismatches);
    return mismatches ? 1 : 0;
}

static p2m_pipeline_int8 pipeline_int8;

/* --int8 MODEL FLOW TICKS EXPECTED [OTHER_FLOW]: the int8 pipeline; a range-flow MODEL
 * behind OTHER_FLOW (the paper's network) must be refused with P2M_ERR_LAYOUT. */
static int check_int8(int argc, char **argv) {
    if (p2m_pipeline_int8_size() != sizeof(p2m_pipeline_int8)) {
        fprintf(stderr, "header and library disagree on p2m_pipeline_int8: %zu vs %zu\n",
                p2m_pipeline_int8_size(), sizeof(p2m_pipeline_int8));
        return 1;
    }
#if !defined(__aarch64__)
    p2m_declare_dotprod(); /* links, and does nothing off aarch64: the same integers follow */
#endif
    size_t mlen, flen, tlen, elen;
    unsigned char *model = slurp(argv[2], &mlen);
    unsigned char *flow = slurp(argv[3], &flen);
    unsigned char *ticks = slurp(argv[4], &tlen);
    unsigned char *expected = slurp(argv[5], &elen);
    if (p2m_pipeline_int8_init(&pipeline_int8, model, mlen, flow, flen / 2, 100) != P2M_ERR_FLOW_MODEL) return 1;
    if (p2m_pipeline_int8_init(&pipeline_int8, model, mlen, NULL, flen, 100) != P2M_ERR_NULL) return 1;
    if (p2m_pipeline_int8_init(&pipeline_int8, model, mlen / 2, flow, flen, 100) != P2M_ERR_MODEL) return 1;
    if (argc == 7) {
        size_t olen;
        unsigned char *other = slurp(argv[6], &olen);
        int e = p2m_pipeline_int8_init(&pipeline_int8, model, mlen, other, olen, 100);
        free(other);
        if (e != P2M_ERR_LAYOUT) { fprintf(stderr, "int8: behind the other flow model: %d, not P2M_ERR_LAYOUT\n", e); return 1; }
        printf("int8: behind the other flow model: refused (P2M_ERR_LAYOUT)\n");
    }
    if (p2m_pipeline_int8_init(&pipeline_int8, model, mlen, flow, flen, 100) != 0) { fprintf(stderr, "int8 init failed\n"); return 1; }
    int r = replay("int8", tick_int8, &pipeline_int8, ticks, tlen, expected, elen);
    free(model); free(flow); free(ticks); free(expected);
    return r;
}

static p2m_pipeline_assoc pipeline_assoc;

static uint32_t assoc_motion = P2M_MOTION_NEAREST;
static const char *assoc_name = NULL; /* --named NAME */

/* p2m_pipeline_assoc_init_named with assoc_name, else p2m_pipeline_assoc_init_motion with
 * assoc_motion, or p2m_pipeline_assoc_init for the nearest matches (check_assoc then replays
 * the other forms of the same config too). */
static int32_t init(p2m_pipeline_assoc *p, const uint8_t *model, size_t len, uint32_t window_ms) {
    if (assoc_name) return p2m_pipeline_assoc_init_named(p, model, len, window_ms, assoc_name);
    if (assoc_motion == P2M_MOTION_NEAREST) return p2m_pipeline_assoc_init(p, model, len, window_ms);
    return p2m_pipeline_assoc_init_motion(p, model, len, window_ms, assoc_motion);
}

/* --assoc MODEL TICKS EXPECTED [--rigid | --named NAME]: the pipeline with motion by
 * association. */
static int check_assoc(char **argv, const char *what) {
    if (p2m_pipeline_assoc_size() != sizeof(p2m_pipeline_assoc)) {
        fprintf(stderr, "header and library disagree on p2m_pipeline_assoc: %zu vs %zu\n",
                p2m_pipeline_assoc_size(), sizeof(p2m_pipeline_assoc));
        return 1;
    }
    size_t mlen, tlen, elen;
    unsigned char *model = slurp(argv[2], &mlen);
    unsigned char *ticks = slurp(argv[3], &tlen);
    unsigned char *expected = slurp(argv[4], &elen);
    p2m_command cmd;
    float goal0[3] = {0, 0, 0};
    p2m_state s0 = {0};
    if (p2m_pipeline_assoc_tick(&pipeline_assoc, 0, NULL, 0, &s0, goal0, &cmd) != P2M_ERR_UNINIT) return 1;
    if (init(&pipeline_assoc, NULL, mlen, 100) != P2M_ERR_NULL) return 1;
    if (init(&pipeline_assoc, model, mlen / 2, 100) != P2M_ERR_MODEL) return 1;
    if (init(&pipeline_assoc, model, mlen, 0) != P2M_ERR_CONFIG) return 1;
    if (p2m_pipeline_assoc_init_motion(&pipeline_assoc, model, mlen, 100, 3) != P2M_ERR_CONFIG) {
        fprintf(stderr, "an unknown motion was not refused\n");
        return 1;
    }
    /* The pointers first: the storage, then the name, then the model. */
    p2m_pipeline_assoc *misaligned = (p2m_pipeline_assoc *)((unsigned char *)&pipeline_assoc + 4);
    const struct { p2m_pipeline_assoc *p; const uint8_t *model; const char *flow; int32_t want; } ptrs[] = {
        {NULL, model, "association", P2M_ERR_NULL},
        {misaligned, model, NULL, P2M_ERR_ALIGN},
        {&pipeline_assoc, model, NULL, P2M_ERR_NULL},
        {&pipeline_assoc, NULL, "no such stage", P2M_ERR_NULL},
    };
    for (size_t i = 0; i < sizeof ptrs / sizeof ptrs[0]; i++) {
        int32_t e = p2m_pipeline_assoc_init_named(ptrs[i].p, ptrs[i].model, mlen, 100, ptrs[i].flow);
        if (e != ptrs[i].want) {
            fprintf(stderr, "named init, pointer case %zu: %d, not %d\n", i, e, ptrs[i].want);
            return 1;
        }
    }
    /* Names that are no flow stage. */
    const char *bad[] = {"association-rigid-26", "association-rigid-07", "association-", "rigid", ""};
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        int32_t e = p2m_pipeline_assoc_init_named(&pipeline_assoc, model, mlen, 100, bad[i]);
        if (e != P2M_ERR_CONFIG) {
            fprintf(stderr, "flow name \"%s\": %d, not P2M_ERR_CONFIG\n", bad[i], e);
            return 1;
        }
    }
    /* The library reads no byte past the name's NUL, nor past P2M_MAX_FLOW_NAME bytes: names
     * placed against a page it may not read (a read past them faults). */
    long page = sysconf(_SC_PAGESIZE);
    unsigned char *pages = mmap(NULL, 2 * (size_t)page, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (pages == MAP_FAILED || mprotect(pages + page, (size_t)page, PROT_NONE) != 0) {
        perror("mmap");
        return 1;
    }
    char *end = (char *)pages + page;
    memset(end - P2M_MAX_FLOW_NAME, 'a', P2M_MAX_FLOW_NAME);
    int32_t e = p2m_pipeline_assoc_init_named(&pipeline_assoc, model, mlen, 100, end - P2M_MAX_FLOW_NAME);
    if (e != P2M_ERR_CONFIG) {
        fprintf(stderr, "an unterminated flow name: %d, not P2M_ERR_CONFIG\n", e);
        return 1;
    }
    memcpy(end - sizeof "association", "association", sizeof "association");
    e = p2m_pipeline_assoc_init_named(&pipeline_assoc, model, mlen, 100, end - sizeof "association");
    if (e != 0) {
        fprintf(stderr, "\"association\" against the page end: %d, not 0\n", e);
        return 1;
    }
    munmap(pages, 2 * (size_t)page);
    if (init(&pipeline_assoc, model, mlen, 100) != 0) { fprintf(stderr, "assoc init failed\n"); return 1; }
    int r = replay(what, tick_assoc, &pipeline_assoc, ticks, tlen, expected, elen);
    /* The same config in its other forms gives the same commands: the nearest matches named
     * by P2M_MOTION_NEAREST and by "association", rigid bodies by "association-rigid". */
    if (r == 0 && !assoc_name && assoc_motion == P2M_MOTION_NEAREST) {
        if (p2m_pipeline_assoc_init_motion(&pipeline_assoc, model, mlen, 100, P2M_MOTION_NEAREST) != 0) {
            fprintf(stderr, "assoc init with P2M_MOTION_NEAREST failed\n");
            return 1;
        }
        r = replay("assoc P2M_MOTION_NEAREST", tick_assoc, &pipeline_assoc, ticks, tlen, expected, elen);
    }
    if (r == 0 && !assoc_name) {
        const char *name = assoc_motion == P2M_MOTION_RIGID ? "association-rigid" : "association";
        if (p2m_pipeline_assoc_init_named(&pipeline_assoc, model, mlen, 100, name) != 0) {
            fprintf(stderr, "assoc init named %s failed\n", name);
            return 1;
        }
        char label[64];
        snprintf(label, sizeof label, "assoc named %s", name);
        r = replay(label, tick_assoc, &pipeline_assoc, ticks, tlen, expected, elen);
    }
    /* An initialised p2m_pipeline_assoc passed as another storage type reads as uninitialised. */
    if (r == 0 && tick_int8(&pipeline_assoc, 0, NULL, 0, &s0, goal0, &cmd) != P2M_ERR_UNINIT) {
        fprintf(stderr, "a p2m_pipeline_assoc passed to p2m_pipeline_int8_tick was not refused\n");
        return 1;
    }
    free(model); free(ticks); free(expected);
    return r;
}

/* Prints each file's declared flow stage, "(none)" where it declares none, or the error. */
static int check_flow_stage(int argc, char **argv) {
    char name[P2M_MAX_FLOW_NAME];
    if (p2m_model_flow_stage(NULL, 0, name) != P2M_ERR_NULL) {
        fprintf(stderr, "a NULL model was not refused\n");
        return 1;
    }
    for (int i = 2; i < argc; i++) {
        size_t len;
        unsigned char *model = slurp(argv[i], &len);
        int32_t r = p2m_model_flow_stage(model, len, name);
        if (r > 0 && (size_t)r == strlen(name)) {
            printf("flow stage: %s\n", name);
        } else if (r == 0 && name[0] == 0) {
            printf("flow stage: (none)\n");
        } else if (r == P2M_ERR_MODEL) {
            printf("flow stage: refused (P2M_ERR_MODEL)\n");
        } else {
            fprintf(stderr, "%s: unexpected %d\n", argv[i], r);
            free(model);
            return 1;
        }
        free(model);
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc >= 2 && strcmp(argv[1], "--flow-stage") == 0) {
        return check_flow_stage(argc, argv);
    }
    if (argc >= 2 && strcmp(argv[1], "--assoc") == 0) {
        const char *what = "assoc";
        char label[64];
        if (argc == 6 && strcmp(argv[5], "--rigid") == 0) {
            assoc_motion = P2M_MOTION_RIGID;
            what = "assoc rigid";
        } else if (argc == 7 && strcmp(argv[5], "--named") == 0) {
            assoc_name = argv[6];
            snprintf(label, sizeof label, "assoc named %s", assoc_name);
            what = label;
        } else if (argc != 5) {
            fprintf(stderr, "usage: %s --assoc MODEL TICKS EXPECTED [--rigid | --named NAME]\n", argv[0]);
            return 2;
        }
        return check_assoc(argv, what);
    }
    if (argc >= 2 && strcmp(argv[1], "--int8") == 0) {
        if (argc != 6 && argc != 7) {
            fprintf(stderr, "usage: %s --int8 MODEL FLOW TICKS EXPECTED [OTHER_FLOW]\n", argv[0]);
            return 2;
        }
        return check_int8(argc, argv);
    }
    if (argc != 4 && argc != 5) {
        fprintf(stderr, "usage: %s MODEL TICKS EXPECTED [RANGE_MODEL]\n", argv[0]);
        return 2;
    }
    if (p2m_pipeline_size() != sizeof(p2m_pipeline) || p2m_pipeline_align() != _Alignof(p2m_pipeline)) {
        fprintf(stderr, "header and library disagree: size %zu vs %zu, align %zu vs %zu\n",
                p2m_pipeline_size(), sizeof(p2m_pipeline), p2m_pipeline_align(), _Alignof(p2m_pipeline));
        return 1;
    }
    size_t mlen, tlen, elen;
    unsigned char *model = slurp(argv[1], &mlen);
    unsigned char *ticks = slurp(argv[2], &tlen);
    unsigned char *expected = slurp(argv[3], &elen);

    p2m_command cmd;
    if (p2m_pipeline_tick(&pipeline, 0, NULL, 0, NULL, NULL, &cmd) != P2M_ERR_NULL) return 1;
    float goal0[3] = {0, 0, 0};
    p2m_state s0 = {0};
    if (p2m_pipeline_tick(&pipeline, 0, NULL, 0, &s0, goal0, &cmd) != P2M_ERR_UNINIT) return 1;
    if (p2m_pipeline_init(&pipeline, model, mlen / 2, 100) != P2M_ERR_MODEL) return 1;
    if (p2m_pipeline_init(&pipeline, model, mlen, 0) != P2M_ERR_CONFIG) return 1;
    if (p2m_pipeline_init((p2m_pipeline *)((unsigned char *)&pipeline + 4), model, mlen, 100) != P2M_ERR_ALIGN) return 1;
    if (argc == 5) {
        size_t rlen;
        unsigned char *range = slurp(argv[4], &rlen);
        int e = p2m_pipeline_init(&pipeline, range, rlen, 100);
        free(range);
        if (e != P2M_ERR_LAYOUT) { fprintf(stderr, "range-flow policy: %d, not P2M_ERR_LAYOUT\n", e); return 1; }
        printf("range-flow policy refused (P2M_ERR_LAYOUT)\n");
    }
    if (p2m_pipeline_init(&pipeline, model, mlen, 100) != 0) { fprintf(stderr, "init failed\n"); return 1; }
    int r = replay("c", tick_block, &pipeline, ticks, tlen, expected, elen);
    /* An initialised p2m_pipeline passed as the other storage type reads as uninitialised. */
    if (r == 0 && tick_int8(&pipeline, 0, NULL, 0, &s0, goal0, &cmd) != P2M_ERR_UNINIT) {
        fprintf(stderr, "a p2m_pipeline passed to p2m_pipeline_int8_tick was not refused\n");
        return 1;
    }
    free(model); free(ticks); free(expected);
    return r;
}
