"""flatc-generated Python for gesture_jax/runtime/schemas/*.fbs: do not edit.

Regenerate with ``gesture_jax/runtime/schemas/regenerate.sh`` (flatc 2.0.8,
Debian's flatbuffers-compiler). Use ``gesture_jax.runtime.messages``, which
verifies buffers before these readers touch them.
"""
