"""A reference that fails during the run (a genuine error, not a bad value): for the
tests of what a sweep does with a failed job.  Importable by ``_target_`` where the
tests folder is on ``PYTHONPATH``."""

from ftadp_torch.systems import SinusoidReference


class FailingReference(SinusoidReference):
    """The paper's sinusoid until ``t_fail`` seconds, then ``RuntimeError``."""

    def __init__(self, t_fail: float = 0.05, **kwargs):
        super().__init__(**kwargs)
        self.t_fail = float(t_fail)

    def forward(self, t):
        if t > self.t_fail:
            raise RuntimeError(f"the reference failed at t={t:.3f} s")
        return super().forward(t)
