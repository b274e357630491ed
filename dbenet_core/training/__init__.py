"""Descriptor training: losses, the trainer (transfer, freezing, distillation, resume, DDP), the
`dbenet train` CLI, the two-stage recipe of the shipped weights and their evaluation report."""
