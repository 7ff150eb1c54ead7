// Shared definitions for every compute shader.
//
// Storage precision is chosen at build time: each shader is compiled twice,
// once with FP16 storage (the default) and once with -DSTORAGE_F32 for the
// engine's FP32 mode. Arithmetic is always f32 (loads widen, stores narrow).
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_int16 : enable

#ifdef STORAGE_F32
#define STORE_T float
#define STORE_T4 vec4
#else
#define STORE_T float16_t
#define STORE_T4 f16vec4
#endif

// SPEC_LOCALS: never combine a specialization constant with another constant
// in an expression (`SPEC == 0u`, `A * B`): glslang emits OpSpecConstantOp,
// which naga's SPIR-V front end (our reflection) rejects. Copy the constant
// into a variable first; the driver still folds it after specialization.

#define DIV_UP(a, b) (((a) + (b) - 1u) / (b))
