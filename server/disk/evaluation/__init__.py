"""Evaluation of DISK against full compute on the synthetic world (`disk eval`)."""
