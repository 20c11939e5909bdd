"""Copy a student checkpoint with another `output_basis` (same weights): the post-hoc probe of the spline head.

    python results/student/reproject.py SRC/student.pt DST/student.pt 16
"""
import os
import sys

import torch

from rapid_planner.models.student import load_student

src, dst, control = sys.argv[1], sys.argv[2], int(sys.argv[3])
checkpoint = torch.load(src, weights_only=False, map_location="cpu")
checkpoint["config"]["output_basis"] = control
checkpoint["metadata"] = dict(checkpoint.get("metadata") or {}, note=f"post-hoc output_basis={control} of {src}")
os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
torch.save(checkpoint, dst)
print(dst, "output_basis", load_student(dst).config.output_basis)
