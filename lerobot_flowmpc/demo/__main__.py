from lerobot_flowmpc.demo.cli import main

main()
