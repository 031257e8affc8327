"""Evaluation: teacher-forced metrics, action-history baselines, predictions, reports and rollouts."""
