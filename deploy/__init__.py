"""Putting the daemon on a Jetson. ``onboard-deploy`` (:mod:`deploy.provision`) reads the inventory
(:mod:`deploy.inventory`), renders every host's files (:mod:`deploy.render`), writes them into the staging
tree (:mod:`deploy.stage`) and installs that on the hosts (:mod:`deploy.remote`); ``onboard-certs``
(:mod:`deploy.certs`) makes the fleet's certificates, :mod:`deploy.acl` the router's access control."""
