"""`harness` subcommands beyond run/bench/compare/list/options/view/train, one module each (see cli_common)."""
