"""The six actions of the task (SPEC section 3), in the order of the policy's logits and of `next_pose`."""

ACTIONS = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown", "Done")
NUM_ACTIONS = len(ACTIONS)
MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, LOOK_UP, LOOK_DOWN, DONE = range(NUM_ACTIONS)
