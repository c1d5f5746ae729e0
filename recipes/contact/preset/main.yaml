# @package _global_
# Default contact run: tiny streams, 32² static + wrist frames, 20 demonstrations.
name: main
