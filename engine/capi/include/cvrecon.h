/*
 * cvrecon.h — C API of the cvrecon engine (C99).
 *
 * A session turns posed RGB frames, pushed one at a time, into a triangle
 * mesh: cvr_add_frame decides online whether a frame is a keyframe and which
 * earlier frames are its sources; cvr_flush runs the reconstruction on the
 * keyframes so far (it may be called again after more frames).
 *
 * Conventions:
 *  - Every function that can fail returns a cvr_status; on failure it changes
 *    nothing and cvr_last_error() describes the problem (naming the argument
 *    or the frame field at fault).
 *  - A session is used by one thread at a time. Sessions are independent.
 *  - Matrices are row-major float arrays. A pose is the 4x4 camera-to-world
 *    transform in metres, OpenCV camera (x right, y down, z forward); K is
 *    the 3x3 pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] of the
 *    image as passed.
 *  - Images are RGB8, row-major, tightly packed (w * h * 3 bytes). Width and
 *    height must be multiples of 32 and the same for every frame of a
 *    session; K may not change by more than 0.5 px between frames.
 *  - Environment variables CVRECON_* (device, submission budget, fence
 *    timeout, ...) apply as for the command line; options override them.
 *
 * Link with -lcvrecon_capi (shared or static library of the cvrecon-capi crate).
 */
#ifndef CVRECON_H
#define CVRECON_H

#include <stdint.h>
#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Status codes. */
typedef enum cvr_status {
    CVR_OK = 0,
    /* A NULL pointer, a bad size or option, or a call out of order
       (e.g. cvr_mesh before cvr_flush, a flush with fewer than 2 keyframes). */
    CVR_INVALID_ARGUMENT = 1,
    /* A frame was rejected: size, pose (finite, rigid: orthonormal rotation with
       det +1, last row 0 0 0 1) or intrinsics (finite, fx, fy > 0, principal
       point inside the image). */
    CVR_BAD_FRAME = 2,
    /* Vulkan or device failure: no device, missing feature or limit, shader,
       timeout, device lost. */
    CVR_DEVICE = 3,
    /* The model file or checkpoint cannot be read or converted. */
    CVR_MODEL = 4,
    /* Host or device memory exhausted, or the memory budget exceeded. */
    CVR_OUT_OF_MEMORY = 5,
    /* An internal error (a bug). After an internal failure a session refuses
       further work: destroy it. */
    CVR_INTERNAL = 6
} cvr_status;

/* Storage precision of device tensors. */
typedef enum cvr_storage {
    CVR_STORAGE_FP16 = 0, /* default: FP16 storage, f32 accumulation */
    CVR_STORAGE_FP32 = 1
} cvr_storage;

/* Options of cvr_session_create. Zero-initialise, then set what you need. */
typedef struct cvr_options {
    /* A Lightning .ckpt, a state-dict .pth or .safetensors, or a model file
       converted by cvrecon-convert (.cvrm). NULL: embedded seeded, UNTRAINED
       weights (for tests; they give no real reconstruction). */
    const char *model_path;
    int storage;          /* a cvr_storage value */
    int device_index;     /* Vulkan device index (cvrecon devices), or -1: the best */
    uint32_t max_tiles;   /* reconstruct only the first N coarse tiles; 0: all */
    uint64_t max_device_bytes; /* device-memory budget of the session (frames and flushes);
                                  0: the default, 1 GiB streaming, none for a whole run */
    int validation;       /* non-zero: Vulkan validation layer on (debugging) */
    uint32_t fragment_every;  /* streaming: a fragment every N keyframes, folded
                                 into a global TSDF; 0: one whole run at flush */
    uint32_t fragment_window; /* streaming: keyframes per fragment; 0: fragment_every
                                 (at least 2) */
} cvr_options;

/* Counters of a session. */
typedef struct cvr_stats {
    uint64_t frames;            /* frames added */
    uint64_t keyframes;         /* of which keyframes */
    uint64_t held_frames;       /* frames whose colour is held in memory */
    uint64_t held_bytes;        /* their bytes */
    uint64_t truncated_walks;   /* source searches cut short by the history bound */
    uint64_t peak_device_bytes; /* peak device memory of the flushes */
    double flush_ms;            /* wall time of the last flush; 0 before one */
    uint64_t encoded_frames;    /* streaming: matching-encoder submissions */
    uint64_t fragments;         /* streaming: fragments run */
    uint64_t global_voxels;     /* streaming: voxels of the global TSDF */
    uint64_t global_bytes;      /* streaming: its device bytes (in the peak) */
} cvr_stats;

/* An opaque session. */
typedef struct cvr_session cvr_session;

/* Creates a session: loads the model and opens the Vulkan device. Returns
   NULL on failure; *out (if out is not NULL) receives the status. */
cvr_session *cvr_session_create(const cvr_options *options, cvr_status *out);

/* Destroys a session and frees everything it holds. NULL is ignored. */
void cvr_session_destroy(cvr_session *session);

/* Adds the next frame. rgb: w * h * 3 bytes; pose: 16 floats (camera-to-world,
   row-major); K: 9 floats (row-major). *is_keyframe (if not NULL) is set to 1
   when the frame became a keyframe, else 0. The data is copied. A streaming
   session (fragment_every > 0) runs a new keyframe's front end here (a failure
   keeps nothing of the frame) and, when one falls due, a fragment (a failure
   there keeps the frame, and the fragment is retried at the next keyframe or
   flush). */
cvr_status cvr_add_frame(cvr_session *session, const uint8_t *rgb, uint32_t w, uint32_t h,
                         const float pose[16], const float K[9], int *is_keyframe);

/* Reconstructs the keyframes so far (blocking; seconds to minutes); streaming:
   runs the due fragment and meshes the global TSDF. On failure the previous
   mesh stays. */
cvr_status cvr_flush(cvr_session *session);

/* The last flush's mesh: *vertices = 3 * *n_vertices floats (x, y, z in
   metres, world frame), *faces = 3 * *n_faces vertex indices (triangles).
   The pointers (NULL for an empty mesh) stay valid until the next call on the
   session. CVR_INVALID_ARGUMENT before the first successful flush. */
cvr_status cvr_mesh(cvr_session *session, const float **vertices, uint32_t *n_vertices,
                    const uint32_t **faces, uint32_t *n_faces);

/* Writes the last flush's mesh to path (UTF-8) as binary little-endian PLY
   with vertex normals, through a temporary file renamed into place: the file
   is complete or not written at all. */
cvr_status cvr_write_mesh(cvr_session *session, const char *path);

/* The session's counters. */
cvr_status cvr_get_stats(cvr_session *session, cvr_stats *out);

/* How many validation-layer messages the session's device has reported (0
   unless created with validation); the latest also becomes cvr_last_error(). */
cvr_status cvr_validation_messages(cvr_session *session, uint32_t *count);

/* A recorded scene's frames, for examples and tests (apps pass their camera's
   frames to cvr_add_frame directly). */
typedef struct cvr_scene cvr_scene;

/* Opens a scene: a scene.json or its folder, a ScanNet export or an ios_logger
   capture. NULL on failure; *out (if out is not NULL) receives the status. */
cvr_scene *cvr_scene_open(const char *path, cvr_status *out);

/* Frame count, image size and intrinsics (K: 9 floats, row-major); each output
   may be NULL. */
cvr_status cvr_scene_info(const cvr_scene *scene, uint32_t *frames, uint32_t *width,
                          uint32_t *height, float K[9]);

/* Frame index: its colour (width * height * 3 bytes of RGB8 into rgb, which
   holds rgb_bytes) and its camera-to-world pose (16 floats, row-major).
   Nothing is written on failure. */
cvr_status cvr_scene_frame(const cvr_scene *scene, uint32_t index, uint8_t *rgb,
                           size_t rgb_bytes, float pose[16]);

/* Destroys a scene. NULL is ignored. */
void cvr_scene_destroy(cvr_scene *scene);

/* The message of the last failed call on this thread ("" if none yet). Valid
   until the next failed call on this thread. */
const char *cvr_last_error(void);

/* The library version, e.g. "0.1.0". */
const char *cvr_version(void);

#ifdef __cplusplus
}
#endif

#endif /* CVRECON_H */
