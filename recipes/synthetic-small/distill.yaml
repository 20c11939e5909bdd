# rapid distill settings of checkpoints/synthetic-small/student.pt (seed: make's SEED; the ablations override steps)
# the sCM x0 student with the spline head (output_basis 16, the default): results/student/README.md
student: scm
steps: 3000
batch_size: 32
