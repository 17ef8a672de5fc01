from facecloud.cli import main

main()
