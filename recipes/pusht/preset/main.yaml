# @package _global_
# The README's main job: tiny streams, 64² frames, 40 demos, ~10 minutes on 2 CPU cores.
name: main
