# Envoy in front of the floorloc pods: HTTP/2 to the clients and to the
# pods, ring hash on the x-building-id request header (clients set it to
# the FloorplanRef's building_id), so a building's floorplan tokens stay
# warm on few pods; retries only on UNAVAILABLE (a pod draining).
apiVersion: v1
kind: ConfigMap
metadata:
  name: floorloc-gateway
data:
  envoy.yaml: |
    static_resources:
      listeners:
        - name: grpc
          address: {socket_address: {address: 0.0.0.0, port_value: 8080}}
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: floorloc
                    codec_type: AUTO
                    route_config:
                      virtual_hosts:
                        - name: floorloc
                          domains: ["*"]
                          routes:
                            - match: {prefix: "/"}
                              route:
                                cluster: floorloc
                                timeout: 0s
                                hash_policy:
                                  - header: {header_name: x-building-id}
                                retry_policy:
                                  retry_on: unavailable
                                  num_retries: 2
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      clusters:
        - name: floorloc
          type: STRICT_DNS
          lb_policy: RING_HASH
          dns_lookup_family: V4_ONLY
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config: {http2_protocol_options: {}}
          health_checks:
            - timeout: 1s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              grpc_health_check: {}
          load_assignment:
            cluster_name: floorloc
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address: {address: floorloc.default.svc.cluster.local, port_value: 50051}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: floorloc-gateway
spec:
  replicas: 2
  selector:
    matchLabels: {app: floorloc-gateway}
  template:
    metadata:
      labels: {app: floorloc-gateway}
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.31-latest
          args: ["-c", "/etc/envoy/envoy.yaml"]
          ports:
            - {containerPort: 8080}
          volumeMounts:
            - {name: config, mountPath: /etc/envoy}
      volumes:
        - name: config
          configMap: {name: floorloc-gateway}
---
apiVersion: v1
kind: Service
metadata:
  name: floorloc-gateway
spec:
  selector: {app: floorloc-gateway}
  ports:
    - {name: grpc, port: 8080, appProtocol: kubernetes.io/h2c}
