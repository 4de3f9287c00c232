# Every host on one machine (`sar bench compose --topology field`): the host's router also joins
# a network shared with the other hosts' compose projects, the stand-in for the radio network,
# under the name SAR_RADIO_ALIAS there (the ground's is what the vehicles' GROUND_ROUTER names).
# Real hosts need none of this: their routers reach each other over the hosts' own network.
services:
  zenoh:
    networks:
      default: {}
      radio:
        aliases: ["${SAR_RADIO_ALIAS:?this host's router name on the radio network}"]
networks:
  radio:
    external: true
    name: ${SAR_RADIO_NETWORK:-sar-radio}
