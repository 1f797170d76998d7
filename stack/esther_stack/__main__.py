from esther_stack.cli import main

main()
