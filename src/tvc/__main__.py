from tvc.tools.cli import entry

entry()
