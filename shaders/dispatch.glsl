// Linear workgroup index of an indirect dispatch whose arguments
// (shaders/dispatch_args.comp, ops::indirect::Cover::Split) split counts
// above 65535 workgroups into x * y.
#ifndef DISPATCH_GLSL
#define DISPATCH_GLSL
#define WG_LINEAR (gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x)
#endif
