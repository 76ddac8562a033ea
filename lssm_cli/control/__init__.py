"""Controllers: scripted collection policies (later: the model-based actor-critic)."""
