/* The embedded test of an exported controller (icjax.export_c), for the STM32F405 of the
 * Crazyflie (Cortex-M4F, single-precision FPU) under QEMU and for the host, from one source.
 *
 * Generic over the controller: "embedded_config.h" (written by icjax/_qemu)
 * includes the generated NAME.h and defines EMB_STEP (NAME_step), EMB_NX, EMB_NU, EMB_NP, the
 * real type emb_real, EMB_COUNT vectors, EMB_SEED, the EMB_NB blocks of the state (one, or one
 * per part of an icjax.decoupled controller: EMB_BLOCK_OFF, EMB_BLOCK_DIM) and float tables:
 * EMB_X_RANGE and EMB_R_RANGE (half-widths of the states' and the references' boxes),
 * EMB_POINTS (points of each block's domain, e.g. vertices of its Omega_v, rows EMB_PT_START[b]
 * .. + EMB_PT_COUNT[b]; none: boxes only) and EMB_KIN (per block: dt > 0 for a kinematic block
 * (p, v) of a double integrator, its half-width, speed, acceleration and shortest segment).
 *
 * The (x, preview) vectors are generated here, on the device (a preview of 801 samples of 4
 * floats is 12.8 kB: none is stored), from an integer PRNG (xorshift32, one seed per vector)
 * and +, -, *, / only (square roots by Newton's method, sines by their series): with -std=c99
 * (no contraction) the host and the Cortex-M4F compute the same bits. Per block, states:
 * convex combinations of 1-3 points scaled into the domain, near its boundary, a bit outside
 * (a point times 1.02..1.5), uniform in the box, near the reference. References over the
 * window, per generic block: constant, step, ramp, minimum-jerk 10t^3 - 15t^4 + 6t^5, rough
 * (per-sample convex combinations) and zero, between levels drawn inside the domain; per
 * kinematic block: minimum-jerk segments through random waypoints (with holds) and sines
 * inside the workspace within the speed and acceleration limits (v the derivative of p),
 * hover, and the experiment's position step. A quarter of the references end inside the
 * window (zero past the end, the convention of export_c), one end for all blocks.
 *
 * Output (floats as the hex of their bits, exactly):
 *   V i input_hash status u_0 .. u_(m-1)     per vector (input_hash: FNV-1a of x and preview)
 *   X i x_0 ..  and  P i r_0 ..               per vector, with -DEMB_DUMP only (host: for JAX)
 *   CHECKSUM h, COUNT n, END                  at the end
 *   ARM ...                                   device-only lines: SysTick ticks of the steps
 *                                             (QEMU -icount: instructions, not cycles), the DWT
 *                                             cycle counter, the stack of the step
 * Everything but the ARM lines must be identical on the host and the device. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "embedded_config.h"

static emb_real x[EMB_NX], preview[(EMB_NP + 1) * EMB_NX], u[EMB_NU];

/* ------------------------------------------------------------------ random numbers */
static uint32_t rng_state;

static uint32_t mix32(uint32_t z)  /* a splitmix32 finaliser: one seed per vector */
{
    z += 0x9e3779b9u;
    z = (z ^ (z >> 16)) * 0x21f0aaadu;
    z = (z ^ (z >> 15)) * 0x735a2d97u;
    return z ^ (z >> 15);
}

static uint32_t next_u32(void)  /* xorshift32 */
{
    uint32_t s = rng_state;
    s ^= s << 13;
    s ^= s >> 17;
    s ^= s << 5;
    return rng_state = s;
}

static float unif(void) { return (float)(next_u32() >> 8) * (1.0f / 16777216.0f); }  /* [0, 1) */
static float between(float a, float b) { return a + (b - a) * unif(); }
static uint32_t below(uint32_t n) { return next_u32() % n; }

/* A convex combination of 1-3 of block b's points times scale (without points: uniform in
 * the block's box of half-widths range, times scale); only the block's coordinates of p. */
static void draw_point(int b, float scale, const float range[EMB_NX], float p[EMB_NX])
{
    int j, off = EMB_BLOCK_OFF[b], dim = EMB_BLOCK_DIM[b];
    if (EMB_PT_COUNT[b] > 0) {
        int k, count = 1 + (int)below(3);
        float w[3], sum = 0;
        uint32_t idx[3];
        for (k = 0; k < count; ++k) {
            w[k] = 0.05f + unif();
            sum += w[k];
            idx[k] = (uint32_t)EMB_PT_START[b] + below((uint32_t)EMB_PT_COUNT[b]);
        }
        for (j = off; j < off + dim; ++j) {
            float s = 0;
            for (k = 0; k < count; ++k) s += w[k] / sum * EMB_POINTS[idx[k]][j];
            p[j] = scale * s;
        }
    } else {
        for (j = off; j < off + dim; ++j) p[j] = scale * between(-1.0f, 1.0f) * range[j];
    }
}

/* ------------------------------------------------------------------ the test vectors */
/* Block b of the state; kinds 0-4 for every block, 5 and 6 (tracking with larger errors) for
 * the kinematic blocks too. */
static void make_state(int b, int kind, const float r0[EMB_NX])
{
    float p[EMB_NX];
    int j, off = EMB_BLOCK_OFF[b], dim = EMB_BLOCK_DIM[b];
    switch (kind) {
    case 0:  /* inside */
        draw_point(b, between(0.2f, 1.0f), EMB_X_RANGE, p);
        break;
    case 1:  /* near the boundary */
        draw_point(b, between(0.9f, 1.0f), EMB_X_RANGE, p);
        break;
    case 2:  /* a bit outside: Omega_v is convex and holds 0, so a point (vertex) times > 1 */
        if (EMB_PT_COUNT[b] > 0) {
            uint32_t k = (uint32_t)EMB_PT_START[b] + below((uint32_t)EMB_PT_COUNT[b]);
            float s = between(1.02f, 1.5f);
            for (j = off; j < off + dim; ++j) p[j] = s * EMB_POINTS[k][j];
        } else {
            for (j = off; j < off + dim; ++j) p[j] = between(1.0f, 1.5f) * (below(2) ? 1.0f : -1.0f) * EMB_X_RANGE[j];
        }
        break;
    case 3:  /* uniform in the box, up to 1.2 times its half-widths */
        {
            float s = between(0.0f, 1.2f);
            for (j = off; j < off + dim; ++j) p[j] = s * between(-1.0f, 1.0f) * EMB_X_RANGE[j];
        }
        break;
    default:  /* tracking: near the reference, errors up to 5 % (kinematic: 2, 10, 30 %) of the box */
        {
            float e = kind == 4 ? (EMB_KIN[b][0] > 0 ? 0.02f : 0.05f) : (kind == 5 ? 0.1f : 0.3f);
            for (j = off; j < off + dim; ++j) p[j] = r0[j] + e * between(-1.0f, 1.0f) * EMB_X_RANGE[j];
        }
        break;
    }
    for (j = off; j < off + dim; ++j) x[j] = (emb_real)p[j];
}

static int preview_last;  /* the reference ends at r_last (zero after it): one for every block */

/* Generic block b: constant, step, ramp, minimum jerk, rough (per-sample convex combinations)
 * or zero, between two levels drawn inside the block's domain. Block 0 draws preview_last. */
static void generic_preview(int b, int shape)
{
    float a[EMB_NX], c[EMB_NX], row;
    int l, j, t0, len, off = EMB_BLOCK_OFF[b], dim = EMB_BLOCK_DIM[b];
    draw_point(b, between(0.0f, 0.9f), EMB_R_RANGE, a);
    draw_point(b, between(0.0f, 0.9f), EMB_R_RANGE, c);
    t0 = (int)below(EMB_NP + 1);
    len = 1 + (int)below(EMB_NP > 0 ? EMB_NP : 1);
    if (b == 0) preview_last = below(4) == 0 ? (int)below(EMB_NP + 1) : EMB_NP;
    for (l = 0; l <= EMB_NP; ++l) {
        float t = (float)(l - t0) / (float)len, s, u1 = 0, u2 = 0;
        t = t < 0 ? 0 : (t > 1 ? 1 : t);
        switch (shape) {
        case 0: s = 0; break;                                              /* constant */
        case 1: s = l >= t0 ? 1.0f : 0.0f; break;                          /* step */
        case 2: s = t; break;                                              /* ramp */
        case 3: s = t * t * t * (10.0f + t * (-15.0f + 6.0f * t)); break;  /* minimum jerk */
        default: s = 0; break;
        }
        if (shape == 4) {  /* rough: u1 a + u2 (1 - u1) c, a convex combination of a, c and 0 */
            u1 = unif();
            u2 = unif();
        }
        for (j = off; j < off + dim; ++j) {
            if (shape == 4) row = u1 * a[j] + u2 * (1.0f - u1) * c[j];
            else if (shape == 5) row = 0;  /* regulation to 0 */
            else row = a[j] + (c[j] - a[j]) * s;
            preview[l * EMB_NX + j] = (emb_real)row;
        }
    }
}

/* ---------------------------------------------- kinematic blocks: (p, v) of a double integrator */
static float root(float a)  /* sqrt(a), a >= 0, by Newton's method from above: + * / only */
{
    float y = a > 1.0f ? a : 1.0f;
    int k;
    if (!(a > 0)) return 0;
    for (k = 0; k < 40; ++k) y = 0.5f * (y + a / y);
    return y;
}

static void sin_cos(float th, float *s, float *c)  /* Taylor series after the reduction to [-pi, pi] */
{
    const float two_pi = 6.28318530718f;
    float t, t2, ps = 0, pc = 0;
    int k = (int)(th / two_pi + (th >= 0 ? 0.5f : -0.5f)), i;
    t = th - (float)k * two_pi;
    t2 = t * t;
    for (i = 19; i >= 1; i -= 2) ps = 1.0f - t2 / (float)((i + 1) * (i + 2)) * ps;   /* Horner of sin t / t */
    for (i = 18; i >= 0; i -= 2) pc = 1.0f - t2 / (float)((i + 1) * (i + 2)) * pc;   /* and of cos t */
    *s = t * ps;
    *c = pc;
}

/* The shortest duration of a quintic rest-to-rest segment of length d within the speed and
 * acceleration limits (peaks 1.875 d / T and 5.774 d / T^2), times 1..2, at least min_T. */
static float duration(float d, const float kin[5])
{
    float T = 1.875f * d / kin[2], Ta = root(5.7735f * d / kin[3]);
    T = (T > Ta ? T : Ta) * between(1.0f, 2.0f);
    return T > kin[4] ? T : kin[4];
}

static float waypoint(float w, float half)  /* the next waypoint: a quarter of them hold (hover) */
{
    return below(4) == 0 ? w : between(-half, half);
}

/* Block b = (p, v) or (p, v, a), kin = (dt, half-width, speed, acceleration, min_T): smooth references
 * inside |p| <= half-width within the speed and acceleration limits, v the derivative of p:
 * 0-2 minimum-jerk segments through random waypoints (the window starts inside a segment),
 * 3 a sine, 4 hover (constant p, v = 0); 5 the experiment's step (p jumps at a random sample,
 * v = 0: not within the limits, the scenario of icjax.references.crazyflie_step). */
static void kinematic_preview(int b, int shape)
{
    const float *kin = EMB_KIN[b];
    float dt = kin[0], half = kin[1], p = 0, v = 0;
    int l, j, off = EMB_BLOCK_OFF[b];
    if (b == 0) preview_last = below(4) == 0 ? (int)below(EMB_NP + 1) : EMB_NP;
    if (shape <= 2) {
        float w0 = between(-half, half), w1 = waypoint(w0, half), d = w1 > w0 ? w1 - w0 : w0 - w1;
        float T = duration(d, kin), t = between(0.0f, T);
        for (l = 0; l <= EMB_NP; ++l) {
            float tau, s, ds;
            while (t >= T) {
                t -= T;
                w0 = w1;
                w1 = waypoint(w0, half);
                d = w1 > w0 ? w1 - w0 : w0 - w1;
                T = duration(d, kin);
            }
            tau = t / T;
            s = tau * tau * tau * (10.0f + tau * (-15.0f + 6.0f * tau));
            ds = 30.0f * tau * tau * (1.0f - tau) * (1.0f - tau) / T;
            p = w0 + s * (w1 - w0);
            v = ds * (w1 - w0);
            preview[l * EMB_NX + off] = (emb_real)p;
            preview[l * EMB_NX + off + 1] = (emb_real)v;
            t += dt;
        }
    } else if (shape == 3) {  /* A sin(phi + w t) about a centre, A w <= speed, A w^2 <= acceleration */
        float A = between(0.05f, 1.0f) * half, centre = between(-1.0f, 1.0f) * (half - A);
        float w_max = kin[2] / A, w_acc = root(kin[3] / A), w, phase = between(-3.14159265f, 3.14159265f);
        w = between(0.1f, 1.0f) * (w_max < w_acc ? w_max : w_acc);
        for (l = 0; l <= EMB_NP; ++l) {
            float s, c;
            sin_cos(phase + w * dt * (float)l, &s, &c);
            preview[l * EMB_NX + off] = (emb_real)(centre + A * s);
            preview[l * EMB_NX + off + 1] = (emb_real)(A * w * c);
        }
    } else {  /* hover at p0; the step: p0 then p1 from sample t0 on */
        float p0 = between(-half, half), p1 = shape == 5 ? between(-half, half) : p0;
        int t0 = (int)below(EMB_NP + 1);
        for (l = 0; l <= EMB_NP; ++l) {
            preview[l * EMB_NX + off] = (emb_real)(l >= t0 ? p1 : p0);
            preview[l * EMB_NX + off + 1] = 0;
        }
    }
    for (l = EMB_NP; l >= 0; --l)  /* a block (p, v, a) of the rate model: the command's reference is the */
        for (j = 2; j < EMB_BLOCK_DIM[b]; ++j) {  /* reference's acceleration, (v_l - v_l-1) / dt, a_0 = a_1 */
            int k = l > 0 ? l : 1;  /* (quadrotor.rate_reference) */
            preview[l * EMB_NX + off + j] =
                (emb_real)((float)(preview[k * EMB_NX + off + 1] - preview[(k - 1) * EMB_NX + off + 1]) / dt);
        }
}

static void make_preview(void)
{
    int b, l, j;
    for (b = 0; b < EMB_NB; ++b) {
        int shape = (int)below(6);
        if (EMB_KIN[b][0] > 0) kinematic_preview(b, shape);
        else generic_preview(b, shape);
    }
    for (l = preview_last + 1; l <= EMB_NP; ++l)  /* zero past the end of the reference */
        for (j = 0; j < EMB_NX; ++j) preview[l * EMB_NX + j] = 0;
}

/* ------------------------------------------------------------------ exact output */
static uint32_t fnv(uint32_t h, const void *data, size_t size)
{
    const unsigned char *p = (const unsigned char *)data;
    size_t i;
    for (i = 0; i < size; ++i) h = (h ^ p[i]) * 16777619u;
    return h;
}

static void put_real(emb_real v)
{
    if (sizeof(emb_real) == 4) {
        uint32_t bits;
        memcpy(&bits, &v, 4);
        printf(" %08lx", (unsigned long)bits);
    } else {
        uint64_t bits;
        memcpy(&bits, &v, sizeof bits < sizeof v ? sizeof bits : sizeof v);
        printf(" %08lx%08lx", (unsigned long)(bits >> 32), (unsigned long)(bits & 0xffffffffu));
    }
}

/* ------------------------------------------------------------------ device-only measurements */
#if defined(__arm__)
extern void initialise_monitor_handles(void);
extern char end;  /* the start of the heap (the linker script) */
#define REG(a) (*(volatile uint32_t *)(a))
#define SYST_CSR REG(0xE000E010)
#define SYST_RVR REG(0xE000E014)
#define SYST_CVR REG(0xE000E018)
#define DEMCR REG(0xE000EDFC)
#define DWT_CTRL REG(0xE0001000)
#define DWT_CYCCNT REG(0xE0001004)
#define PAINT 0xC5ACCE55u
#ifndef EMB_STACK_PROBE
#define EMB_STACK_PROBE 16384u  /* bytes below main's stack pointer painted before each step */
#endif
#endif

int main(void)
{
    uint32_t total = 2166136261u;
    int i, j, counts[6] = {0};
#if defined(__arm__)
    uint32_t *sp, *floor, ticks_max = 0, ticks_min = 0xffffffffu, overhead, t0, t1, c0, c1;
    unsigned long long ticks_sum = 0, cycles_sum = 0;
    unsigned long stack_max = 0;
    initialise_monitor_handles();
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    floor = sp - EMB_STACK_PROBE / 4;
    if ((char *)floor < &end + 8192) floor = (uint32_t *)(void *)(&end + 8192);  /* leave the heap its room */
    SYST_RVR = 0xFFFFFFu;  /* SysTick on the processor clock, no interrupt */
    SYST_CVR = 0;
    SYST_CSR = 5;
    DEMCR |= 1u << 24;  /* TRCENA, then the DWT cycle counter (not emulated by QEMU 7.2: reads 0) */
    DWT_CYCCNT = 0;
    DWT_CTRL |= 1u;
    t0 = SYST_CVR;
    t1 = SYST_CVR;
    overhead = (t0 - t1) & 0xFFFFFFu;
#endif
    for (i = 0; i < EMB_COUNT; ++i) {
        uint32_t h = 2166136261u;
        float r0[EMB_NX];
        int status;
        rng_state = mix32(EMB_SEED + 0x632be5abu * (uint32_t)i) | 1u;
        make_preview();
        for (j = 0; j < EMB_NX; ++j) r0[j] = (float)preview[j];
        for (j = 0; j < EMB_NB; ++j) make_state(j, (int)below(EMB_KIN[j][0] > 0 ? 7 : 5), r0);
        h = fnv(h, x, sizeof x);
        h = fnv(h, preview, sizeof preview);
#if defined(EMB_DUMP)
        printf("X %d", i);
        for (j = 0; j < EMB_NX; ++j) put_real(x[j]);
        printf("\nP %d", i);
        for (j = 0; j < (EMB_NP + 1) * EMB_NX; ++j) put_real(preview[j]);
        printf("\n");
#endif
#if defined(__arm__)
        {
            volatile uint32_t *w;
            for (w = floor; w < sp; ++w) *w = PAINT;  /* below main's frame: the step's alone (the loop itself runs in registers) */
        }
        c0 = DWT_CYCCNT;
        t0 = SYST_CVR;
        status = EMB_STEP(x, preview, u);
        t1 = SYST_CVR;
        c1 = DWT_CYCCNT;
        {
            uint32_t d = ((t0 - t1) & 0xFFFFFFu) - overhead;
            volatile uint32_t *w = floor;
            unsigned long used;
            ticks_sum += d;
            if (d > ticks_max) ticks_max = d;
            if (d < ticks_min) ticks_min = d;
            cycles_sum += c1 - c0;
            while (w < sp && *w == PAINT) ++w;
            used = (unsigned long)((char *)sp - (char *)w);
            if (used > stack_max) stack_max = used;
        }
#else
        status = EMB_STEP(x, preview, u);
#endif
        for (j = 0; j < 6; ++j) counts[j] += (status >> j) & 1;
        printf("V %d %08lx %d", i, (unsigned long)h, status);
        for (j = 0; j < EMB_NU; ++j) put_real(u[j]);
        printf("\n");
        total = fnv(total, &h, sizeof h);
        total = fnv(total, &status, sizeof status);
        total = fnv(total, u, sizeof u);
    }
    printf("COUNT %d bits %d %d %d %d %d %d\n", EMB_COUNT, counts[0], counts[1], counts[2], counts[3], counts[4], counts[5]);
    printf("CHECKSUM %08lx\n", (unsigned long)total);
#if defined(__arm__)
    printf("ARM TICKS %llu %lu %lu %lu\n", ticks_sum, (unsigned long)ticks_min, (unsigned long)ticks_max, (unsigned long)overhead);
    printf("ARM CYCCNT %llu\n", cycles_sum);
    printf("ARM STACK %lu %lu\n", stack_max, (unsigned long)((char *)sp - (char *)floor));
#endif
    printf("END\n");
    return 0;
}
