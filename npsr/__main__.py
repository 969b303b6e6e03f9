from npsr.cli import entry

entry()
