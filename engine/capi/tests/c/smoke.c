/* Smoke test of the C API from C: create a session, make a few bad calls,
   check their codes, destroy it. argv[1]: a model path, or "-" for the
   embedded seeded model. Exit code 0 on success. */
#include "cvrecon.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures = 0;

static void expect(const char *what, cvr_status got, cvr_status want, const char *needle) {
    const char *msg = cvr_last_error();
    if (got != want || (needle && !strstr(msg, needle))) {
        fprintf(stderr, "FAIL %s: status %d (want %d), message: %s\n", what, (int)got, (int)want, msg);
        failures++;
    } else {
        printf("ok   %s: %d %s\n", what, (int)got, got == CVR_OK ? "" : msg);
    }
}

int main(int argc, char **argv) {
    cvr_options o;
    memset(&o, 0, sizeof o);
    o.model_path = (argc > 1 && strcmp(argv[1], "-") != 0) ? argv[1] : NULL;
    o.storage = CVR_STORAGE_FP16;
    o.device_index = -1;
    o.max_tiles = 1;
    o.validation = 1;
    printf("cvrecon %s, model %s\n", cvr_version(), o.model_path ? o.model_path : "(seeded)");

    cvr_status st = CVR_INTERNAL;
    expect("create(NULL)", (cvr_session_create(NULL, &st), st), CVR_INVALID_ARGUMENT, "options");
    o.fragment_every = 2;
    o.fragment_window = 1;
    cvr_session *bad = cvr_session_create(&o, &st);
    expect("create(fragment_window = 1)", st, CVR_INVALID_ARGUMENT, "window");
    if (bad) {
        fprintf(stderr, "FAIL create(fragment_window = 1) returned a session\n");
        failures++;
        cvr_session_destroy(bad);
    }
    o.fragment_window = 0; /* streaming: a fragment every 2 keyframes, window 2 */
    cvr_session *s = cvr_session_create(&o, &st);
    expect("create(streaming)", st, CVR_OK, NULL);
    if (!s) return 1;

    enum { W = 64, H = 32 };
    static uint8_t rgb[W * H * 3];
    float pose[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    float K[9] = {50, 0, 32, 0, 50, 16, 0, 0, 1};
    int kf = -1;
    expect("add_frame(rgb NULL)", cvr_add_frame(s, NULL, W, H, pose, K, &kf), CVR_INVALID_ARGUMENT, "rgb");
    expect("add_frame(40x32)", cvr_add_frame(s, rgb, 40, 32, pose, K, &kf), CVR_BAD_FRAME, "image size");
    pose[5] = 2.0f; /* not a rotation */
    expect("add_frame(scaled pose)", cvr_add_frame(s, rgb, W, H, pose, K, &kf), CVR_BAD_FRAME, "pose");
    pose[5] = 1.0f;
    pose[3] = NAN;
    expect("add_frame(NaN pose)", cvr_add_frame(s, rgb, W, H, pose, K, &kf), CVR_BAD_FRAME, "non-finite");
    pose[3] = 0.0f;
    K[0] = 0.0f;
    expect("add_frame(fx = 0)", cvr_add_frame(s, rgb, W, H, pose, K, &kf), CVR_BAD_FRAME, "intrinsics");
    K[0] = 50.0f;
    expect("add_frame", cvr_add_frame(s, rgb, W, H, pose, K, &kf), CVR_OK, NULL);
    cvr_stats stats;
    expect("get_stats", cvr_get_stats(s, &stats), CVR_OK, NULL);
    if (stats.frames != 1 || kf != 0) {
        fprintf(stderr, "FAIL frames %llu (want 1), is_keyframe %d (want 0)\n",
                (unsigned long long)stats.frames, kf);
        failures++;
    }
    expect("flush(1 frame)", cvr_flush(s), CVR_INVALID_ARGUMENT, "keyframe");
    const float *v = NULL;
    const uint32_t *f = NULL;
    uint32_t nv = 0, nf = 0;
    expect("mesh before flush", cvr_mesh(s, &v, &nv, &f, &nf), CVR_INVALID_ARGUMENT, "flush");
    uint32_t n = 0;
    expect("validation_messages", cvr_validation_messages(s, &n), CVR_OK, NULL);
    if (n != 0) {
        fprintf(stderr, "FAIL %u validation messages, the last: %s\n", n, cvr_last_error());
        failures++;
    }
    cvr_session_destroy(s);
    cvr_session_destroy(NULL);
    printf("%s\n", failures ? "FAILED" : "PASSED");
    return failures ? 1 : 0;
}
