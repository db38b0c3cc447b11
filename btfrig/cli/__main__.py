from btfrig.cli import program

program()
