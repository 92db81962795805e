/* Runs the recorded tick sequence through libp2m_capi and checks every command bit for bit
 * against the Rust core's (fixtures/capi/expected.bin, recorded by `cargo run -p
 * p2m-fixtures`). Usage: check MODEL.p2mm TICKS.bin EXPECTED.bin */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "p2m.h"

_Static_assert(sizeof(p2m_batch) == 40 + 2 * sizeof(void *), "p2m_batch layout");
_Static_assert(sizeof(p2m_state) == 48, "p2m_state layout");
_Static_assert(sizeof(p2m_command) == 16, "p2m_command layout");
_Static_assert(_Alignof(p2m_pipeline) == P2M_PIPELINE_ALIGN, "p2m_pipeline alignment");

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

int main(int argc, char **argv) {
    if (argc != 4) { fprintf(stderr, "usage: %s MODEL TICKS EXPECTED\n", argv[0]); return 2; }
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
    if (p2m_pipeline_init(&pipeline, model, mlen, 100) != 0) { fprintf(stderr, "init failed\n"); return 1; }

    size_t n_ticks = elen / sizeof(p2m_command), mismatches = 0, policy = 0;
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
        if (p2m_pipeline_tick(&pipeline, now, &b, 1, &st, goal, &cmd) != 0) { fprintf(stderr, "tick %zu failed\n", k); return 1; }
        free(pts);
        p2m_command want;
        memcpy(&want, expected + k * sizeof want, sizeof want);
        if (memcmp(&cmd, &want, sizeof cmd) != 0) {
            if (mismatches++ < 5)
                fprintf(stderr, "tick %zu: got (%.9g %.9g %.9g) flags %u, want (%.9g %.9g %.9g) flags %u\n", k,
                        cmd.accel_m_s2[0], cmd.accel_m_s2[1], cmd.accel_m_s2[2], cmd.flags,
                        want.accel_m_s2[0], want.accel_m_s2[1], want.accel_m_s2[2], want.flags);
        }
        policy += (cmd.flags & P2M_FLAG_POLICY_COMMAND) != 0;
    }
    if (at != tlen) { fprintf(stderr, "ticks file has %zu trailing bytes\n", tlen - at); return 1; }
    printf("c: %zu ticks, %zu policy commands, %zu mismatches\n", n_ticks, policy, mismatches);
    free(model); free(ticks); free(expected);
    return mismatches ? 1 : 0;
}
