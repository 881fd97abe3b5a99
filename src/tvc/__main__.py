from tvc.tools.cli import entry

if __name__ == "__main__":  # not when a spawned process (the load monitor's) imports the main module again
    entry()
