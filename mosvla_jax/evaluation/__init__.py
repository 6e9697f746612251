"""Evaluation: restore trained runs, adapt coefficients (few-sample or one-shot), L1 tables and plots."""
