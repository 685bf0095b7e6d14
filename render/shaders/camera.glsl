// Per-eye camera: eye-frame direction -> world through the head rotation; origin at the eye position.
uniform mat3 u_head;          // head -> world rotation (from the pose quaternion)
uniform vec3 u_eye_pos[2];    // world eye positions (scene viewer + neck-model eye offsets)
