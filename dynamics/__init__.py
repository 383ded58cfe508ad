"""Learned AUV dynamics: data, uncertainty models, rehearsal buffers and the online learner."""
