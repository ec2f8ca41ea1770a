"""Jobs: their life in the job table (lifecycle), how they reach the workers (broker), the
training presets and the task vocabulary (presets), and the paper's comparison (studies)."""
