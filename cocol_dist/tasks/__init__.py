"""The paper's tasks as `runner.Task`s (data, model, loss, metrics, paper defaults)."""
