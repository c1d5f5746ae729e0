# @package _global_
# Paper-faithful observations: state = agent xy only, the block seen through the pixels alone.
# Same budget as the main job; measured at random level here (see recipes/pusht/README.md): locating
# the block from pixels needs far more training than a 10-minute CPU run gives.
name: pixels
env: {block_pose_in_state: false}
