# rapid distill settings of checkpoints/synthetic-small/student.pt (seed: make's SEED; the ablations override steps)
steps: 3000
batch_size: 32
