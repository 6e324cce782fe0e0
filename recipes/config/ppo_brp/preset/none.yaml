# @package _global_
# today's defaults (the schema's and config.yaml's values)
