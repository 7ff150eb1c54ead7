/* Streams a scene folder's frames into a session, one at a time as a camera
   would deliver them, and writes the mesh.

   usage: stream SCENE OUT.ply [MODEL|-] [TILES] [FRAGMENT_EVERY]
   SCENE: a scene.json or its folder; MODEL "-" (or absent): the embedded
   seeded model; TILES: reconstruct only the first N tiles of each region (0:
   all); FRAGMENT_EVERY: a fragment every N keyframes (0: one whole run at the
   end). Exit code 0 when a non-empty mesh was written. */
#include "cvrecon.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int fail(const char *what, cvr_status st) {
    fprintf(stderr, "stream: %s failed (status %d): %s\n", what, (int)st, cvr_last_error());
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s SCENE OUT.ply [MODEL|-] [TILES] [FRAGMENT_EVERY]\n", argv[0]);
        return 2;
    }
    cvr_status st = CVR_INTERNAL;
    cvr_scene *scene = cvr_scene_open(argv[1], &st);
    if (!scene) return fail("cvr_scene_open", st);
    uint32_t frames = 0, w = 0, h = 0;
    float K[9];
    st = cvr_scene_info(scene, &frames, &w, &h, K);
    if (st != CVR_OK) return fail("cvr_scene_info", st);

    cvr_options o;
    memset(&o, 0, sizeof o);
    o.model_path = (argc > 3 && strcmp(argv[3], "-") != 0) ? argv[3] : NULL;
    o.storage = CVR_STORAGE_FP16;
    o.device_index = -1;
    o.max_tiles = argc > 4 ? (uint32_t)strtoul(argv[4], NULL, 10) : 0;
    o.fragment_every = argc > 5 ? (uint32_t)strtoul(argv[5], NULL, 10) : 3;
    o.validation = 1;
    cvr_session *s = cvr_session_create(&o, &st);
    if (!s) return fail("cvr_session_create", st);

    size_t bytes = (size_t)w * h * 3;
    uint8_t *rgb = malloc(bytes);
    if (!rgb) return 1;
    float pose[16];
    int keyframes = 0;
    for (uint32_t i = 0; i < frames; i++) {
        st = cvr_scene_frame(scene, i, rgb, bytes, pose);
        if (st != CVR_OK) return fail("cvr_scene_frame", st);
        int kf = 0;
        st = cvr_add_frame(s, rgb, w, h, pose, K, &kf);
        if (st != CVR_OK) return fail("cvr_add_frame", st);
        keyframes += kf;
    }
    free(rgb);
    st = cvr_flush(s);
    if (st != CVR_OK) return fail("cvr_flush", st);
    const float *v = NULL;
    const uint32_t *f = NULL;
    uint32_t nv = 0, nf = 0;
    st = cvr_mesh(s, &v, &nv, &f, &nf);
    if (st != CVR_OK) return fail("cvr_mesh", st);
    st = cvr_write_mesh(s, argv[2]);
    if (st != CVR_OK) return fail("cvr_write_mesh", st);
    cvr_stats stats;
    st = cvr_get_stats(s, &stats);
    if (st != CVR_OK) return fail("cvr_get_stats", st);
    uint32_t messages = 0;
    st = cvr_validation_messages(s, &messages);
    if (st != CVR_OK) return fail("cvr_validation_messages", st);
    printf("frames %u, keyframes %d, fragments %llu, frames encoded %llu, global voxels %llu "
           "(%.1f MiB on the device), peak device memory %.1f MiB, mesh %u vertices %u "
           "triangles -> %s, validation messages %u\n",
           frames, keyframes, (unsigned long long)stats.fragments,
           (unsigned long long)stats.encoded_frames, (unsigned long long)stats.global_voxels,
           (double)stats.global_bytes / 1048576.0, (double)stats.peak_device_bytes / 1048576.0,
           nv, nf, argv[2], messages);
    cvr_session_destroy(s);
    cvr_scene_destroy(scene);
    if (messages != 0) {
        fprintf(stderr, "stream: %u validation messages, the last: %s\n", messages, cvr_last_error());
        return 1;
    }
    return nv > 0 && nf > 0 ? 0 : 1;
}
