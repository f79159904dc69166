"""The command-line client of a tolfarm farm (`tolfarm submit/jobs/status/cancel/fetch`): talks to the
public REST API only, over httpx."""
