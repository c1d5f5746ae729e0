# @package _global_
# The README's main job: the defaults of config.yaml (tiny streams, 32² frames, 80 demos, 4500 steps), ~8.5 minutes here.
name: main
