/*
 * p2m: the point-to-motion tick as a C ABI (a no_std static library, libp2m_capi.a).
 *
 * One p2m_pipeline holds everything (geometry window, frame and flow queues, block-matching
 * flow, the policy); it lives in memory the caller provides, sized and aligned here. Nothing
 * allocates. Every function checks its pointers and returns P2M_ERR_* instead of crashing.
 *
 *   static p2m_pipeline p;                         // 1.5 MiB: static or heap, not stack
 *   p2m_pipeline_init(&p, model, model_len, 100);  // a core policy model file (.p2mm)
 *   p2m_pipeline_tick(&p, now_us, batches, n, &state, goal, &cmd);
 *
 * p2m_pipeline_int8 is the same with the int8 flow network as the flow stage (the paper's
 * models/flow.p2mm, or models/flow-range.p2mm for a range-flow policy, whose 4 x 36 x 6
 * observation carries the change of range; block matching cannot give it):
 *
 *   static p2m_pipeline_int8 q;                    // 2 MiB
 *   p2m_pipeline_int8_init(&q, model, model_len, flow, flow_len, 100);
 *   p2m_pipeline_int8_tick(&q, now_us, batches, n, &state, goal, &cmd);
 *
 * p2m_pipeline_assoc has motion by association as the flow stage (no flow model: each
 * cell's point is matched with the nearest hit of the fine grid 0.2 s older, placed in the
 * world by the drone's positions; all three channels, the change of range included), for a
 * policy of either layout (the paper-layout policy, models/paper/policy.p2mm, flies on
 * p2m_pipeline_int8 with models/flow.p2mm). p2m_pipeline_assoc_init takes the nearest
 * matches as the motion (models/policy-nearest.p2mm was trained on them);
 * p2m_pipeline_assoc_init_motion names the way matches become motion: P2M_MOTION_RIGID
 * moves each compact surface as one body (a column or a walker sliding across the line of
 * sight reads its motion, where the nearest matches read it near zero), over 10 ticks
 * between the grids (models/policy-rigid10.p2mm was trained on it).
 * p2m_pipeline_assoc_init_named takes an association flow stage by the name p2m bench
 * --flow takes: the shipped policy (models/policy.p2mm, the range-flow layout) flies on
 * "association-rigid-7", rigid bodies over 7 ticks:
 *
 *   static p2m_pipeline_assoc a;                   // 2 MiB
 *   p2m_pipeline_assoc_init_named(&a, model, model_len, 100, "association-rigid-7");
 *   p2m_pipeline_assoc_tick(&a, now_us, batches, n, &state, goal, &cmd);
 *
 * The numbers below are asserted by the Rust side at compile time and by the C test
 * (capi/tests/check.c) at run time.
 */
#ifndef P2M_H
#define P2M_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define P2M_PIPELINE_SIZE 1572864
#define P2M_PIPELINE_INT8_SIZE 2097152
#define P2M_PIPELINE_ASSOC_SIZE 2097152
#define P2M_PIPELINE_ALIGN 16
#define P2M_MAX_BATCHES 64

#define P2M_ERR_NULL (-1)    /* a required pointer is NULL */
#define P2M_ERR_ALIGN (-2)   /* the pipeline storage is not P2M_PIPELINE_ALIGN-aligned */
#define P2M_ERR_CONFIG (-3)  /* window_ms out of range (1..=120), or an unknown motion or flow name */
#define P2M_ERR_MODEL (-4)   /* the model file was refused (damaged, wrong shape, NaN...) */
#define P2M_ERR_BATCHES (-5) /* more than P2M_MAX_BATCHES batches in one tick */
#define P2M_ERR_UNINIT (-6)  /* p2m_pipeline_init has not succeeded on this storage */
#define P2M_ERR_LAYOUT (-7)  /* a range-flow policy (4 x 36 x 6) behind a flow stage without range change */
#define P2M_ERR_FLOW_MODEL (-8) /* the flow model file was refused */

/* p2m_pipeline_assoc_init_motion's motion */
#define P2M_MOTION_NEAREST 0u /* the nearest matches (p2m_pipeline_assoc_init's) */
#define P2M_MOTION_RIGID 1u   /* each compact surface moved as one body */
/* p2m_pipeline_assoc_init_named reads at most this many bytes of the name, its NUL included */
#define P2M_MAX_FLOW_NAME 32

/* p2m_command.flags */
#define P2M_FLAG_POLICY_COMMAND (1u << 0) /* the command is the policy's; else the safe brake */
#define P2M_FLAG_NOT_CONFIGURED (1u << 1)
#define P2M_FLAG_STATE_STALE (1u << 2)    /* older than 100 ms, or from the future */
#define P2M_FLAG_STATE_BAD (1u << 3)      /* a non-finite value */
#define P2M_FLAG_GOAL_BAD (1u << 4)
#define P2M_FLAG_LIDAR_STALE (1u << 5)    /* no points accepted for 100 ms */
#define P2M_FLAG_OUTPUT_BAD (1u << 6)     /* policy output non-finite or above 15 m/s^2 */

typedef struct p2m_pipeline {
    _Alignas(P2M_PIPELINE_ALIGN) unsigned char opaque[P2M_PIPELINE_SIZE];
} p2m_pipeline;

typedef struct p2m_pipeline_int8 {
    _Alignas(P2M_PIPELINE_ALIGN) unsigned char opaque[P2M_PIPELINE_INT8_SIZE];
} p2m_pipeline_int8;

typedef struct p2m_pipeline_assoc {
    _Alignas(P2M_PIPELINE_ALIGN) unsigned char opaque[P2M_PIPELINE_ASSOC_SIZE];
} p2m_pipeline_assoc;

/* Sensor-frame points sharing a timestamp and the vehicle pose at capture. 56 bytes on
 * 64-bit targets. */
typedef struct p2m_batch {
    int64_t time_us;
    float position_m[3];     /* world, z up */
    float attitude_wxyz[4];  /* body to world, Hamilton */
    const float *points_xyz; /* 3 * n_points floats */
    uint32_t n_points;
} p2m_batch;

/* The vehicle state estimate. 48 bytes. */
typedef struct p2m_state {
    int64_t time_us;
    float position_m[3];
    float velocity_m_s[3];
    float attitude_wxyz[4];
} p2m_state;

/* The command of a tick. 16 bytes. */
typedef struct p2m_command {
    float accel_m_s2[3]; /* world frame, gravity excluded */
    uint32_t flags;      /* P2M_FLAG_* */
} p2m_command;

size_t p2m_pipeline_size(void);
size_t p2m_pipeline_align(void);
int32_t p2m_pipeline_init(p2m_pipeline *p, const uint8_t *model, size_t model_len, uint32_t window_ms);
int32_t p2m_pipeline_tick(p2m_pipeline *p, int64_t now_us, const p2m_batch *batches, size_t n_batches,
                          const p2m_state *state, const float goal_m[3], p2m_command *out);

size_t p2m_pipeline_int8_size(void);
int32_t p2m_pipeline_int8_init(p2m_pipeline_int8 *p, const uint8_t *model, size_t model_len, const uint8_t *flow,
                               size_t flow_len, uint32_t window_ms);
int32_t p2m_pipeline_int8_tick(p2m_pipeline_int8 *p, int64_t now_us, const p2m_batch *batches, size_t n_batches,
                               const p2m_state *state, const float goal_m[3], p2m_command *out);

size_t p2m_pipeline_assoc_size(void);
/* The nearest matches (P2M_MOTION_NEAREST); the shipped policy needs "association-rigid-7"
 * (p2m_pipeline_assoc_init_named). */
int32_t p2m_pipeline_assoc_init(p2m_pipeline_assoc *p, const uint8_t *model, size_t model_len, uint32_t window_ms);
int32_t p2m_pipeline_assoc_init_motion(p2m_pipeline_assoc *p, const uint8_t *model, size_t model_len,
                                       uint32_t window_ms, uint32_t motion);
/* An association flow stage by name, as p2m bench --flow takes it: "association" or
 * "association-rigid" (as P2M_MOTION_NEAREST / P2M_MOTION_RIGID), either with "-TICKS" (1 to
 * 25 ticks between the grids, no leading zero: "association-rigid-7"). NUL-terminated, at
 * most P2M_MAX_FLOW_NAME bytes read; P2M_ERR_NULL for NULL (after p), P2M_ERR_CONFIG for
 * another or an unterminated name. */
int32_t p2m_pipeline_assoc_init_named(p2m_pipeline_assoc *p, const uint8_t *model, size_t model_len,
                                      uint32_t window_ms, const char *flow);
int32_t p2m_pipeline_assoc_tick(p2m_pipeline_assoc *p, int64_t now_us, const p2m_batch *batches, size_t n_batches,
                                const p2m_state *state, const float goal_m[3], p2m_command *out);

/* The flow stage the policy model file declares it was trained behind (p2m model
 * flow-stage), NUL-terminated into out: its length, 0 (out[0] = NUL) where the file declares
 * none, P2M_ERR_NULL for a NULL pointer, P2M_ERR_MODEL for a refused file (damaged, or not a
 * policy). An association stage's name goes to p2m_pipeline_assoc_init_named; "network" is
 * an int8 flow network (p2m_pipeline_int8_init); "block" is p2m_pipeline_init's block
 * matching; "none" (the ablations') has no pipeline in this ABI. */
int32_t p2m_model_flow_stage(const uint8_t *model, size_t model_len, char out[P2M_MAX_FLOW_NAME]);

/* aarch64: the CPU has the dot-product instructions (FEAT_DotProd; on Linux
 * getauxval(AT_HWCAP) & HWCAP_ASIMDDP), which a no_std library cannot ask the OS. Call it
 * before p2m_pipeline_int8_init and the int8 network runs its sdot kernels; never call it on
 * a core without them (an undefined instruction). Does nothing on other targets. */
void p2m_declare_dotprod(void);

#ifdef __cplusplus
}
#endif

#endif /* P2M_H */
