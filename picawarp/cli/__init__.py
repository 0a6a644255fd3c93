"""The command-line programs: argparse and printing only."""
