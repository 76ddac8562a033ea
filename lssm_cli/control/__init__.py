"""Controllers: scripted collection policies (``scripted``, the drone's PID explorer ``pid``),
the model-based actor-critic of thesis chapter 3 (``mbac``), the SAC baseline (``sac``), and
loading any policy checkpoint to act (``runtime``)."""
