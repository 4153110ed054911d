# BREATH-VL navigator stack. Today it holds the offline tools; the deployable stack
# issue adds redis, the gateway and the perception / vlm / registration services.
#
#   docker-compose run --rm demo      # generate the phantom case and its report into ./out/demo
services:
  demo:
    build:
      context: .
      dockerfile: deploy/Dockerfile
    image: breathvl:0.1.0
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        breathvl sim case --seed 7 --frames 300 --out /out/demo/case &&
        breathvl report --case /out/demo/case --out /out/demo/report.html
    volumes:
      - ./out:/out
    network_mode: none
