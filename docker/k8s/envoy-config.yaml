# Envoy in front of palm-serve replicas, written by palm-envoy: regenerate it, do not edit
#   palm-envoy palm-0=palm-0.palm:50051 palm-1=palm-1.palm:50051 --listen 0.0.0.0:8080 --tls-cert /etc/palm-envoy/tls/tls.crt --tls-key /etc/palm-envoy/tls/tls.key --upstream-ca /etc/palm-envoy/upstream/ca.crt -o docker/k8s/envoy-config.yaml
admin:
  address:
    socket_address:
      address: 127.0.0.1
      port_value: 9901
static_resources:
  listeners:
  - name: palm
    address:
      socket_address:
        address: 0.0.0.0
        port_value: 8080
    filter_chains:
    - filters:
      - name: envoy.filters.network.http_connection_manager
        typed_config:
          '@type': type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
          stat_prefix: palm
          codec_type: AUTO
          route_config:
            name: palm
            virtual_hosts:
            - name: palm
              domains:
              - '*'
              routes:
              - match:
                  path: /palm.v1.PolicyService/Reset
                route: &id001
                  cluster: palm_any
                  timeout: 0s
                  max_stream_duration: &id002
                    grpc_timeout_header_max: 0s
                  retry_policy:
                    retry_on: unavailable,connect-failure,reset,refused-stream
                    num_retries: 2
                    retry_host_predicate:
                    - name: envoy.retry_host_predicates.previous_hosts
                      typed_config:
                        '@type': type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                    host_selection_retry_max_attempts: 3
              - match:
                  path: /palm.v1.PolicyService/ImportEpisode
                route: *id001
              - match:
                  prefix: /
                  headers:
                  - name: x-palm-replica
                    present_match: true
                route:
                  cluster_header: x-palm-replica
                  timeout: 0s
                  max_stream_duration: *id002
              - match:
                  prefix: /
                route:
                  cluster: palm_any
                  timeout: 0s
                  max_stream_duration: *id002
          http_filters:
          - name: envoy.filters.http.router
            typed_config:
              '@type': type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      transport_socket:
        name: envoy.transport_sockets.tls
        typed_config:
          '@type': type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.DownstreamTlsContext
          common_tls_context:
            alpn_protocols:
            - h2
            tls_certificates:
            - certificate_chain:
                filename: /etc/palm-envoy/tls/tls.crt
              private_key:
                filename: /etc/palm-envoy/tls/tls.key
  clusters:
  - name: palm_any
    type: STRICT_DNS
    lb_policy: LEAST_REQUEST
    load_assignment:
      cluster_name: palm_any
      endpoints:
      - lb_endpoints:
        - endpoint:
            address:
              socket_address:
                address: palm-0.palm
                port_value: 50051
        - endpoint:
            address:
              socket_address:
                address: palm-1.palm
                port_value: 50051
    common_lb_config:
      healthy_panic_threshold:
        value: 0.0
    health_checks:
    - timeout: 1s
      interval: 1s
      no_traffic_interval: 1s
      unhealthy_threshold: 1
      healthy_threshold: 1
      grpc_health_check:
        service_name: palm.v1.Placement
    outlier_detection:
      consecutive_5xx: 3
      consecutive_gateway_failure: 1
      interval: 1s
      base_ejection_time: 5s
      max_ejection_percent: 100
    connect_timeout: 1s
    typed_extension_protocol_options: &id003
      envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
        '@type': type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
        explicit_http_config:
          http2_protocol_options: {}
    transport_socket: &id004
      name: envoy.transport_sockets.tls
      typed_config:
        '@type': type.googleapis.com/envoy.extensions.transport_sockets.tls.v3.UpstreamTlsContext
        common_tls_context:
          alpn_protocols:
          - h2
          validation_context:
            trusted_ca:
              filename: /etc/palm-envoy/upstream/ca.crt
  - name: palm-0
    type: STRICT_DNS
    load_assignment:
      cluster_name: palm-0
      endpoints:
      - lb_endpoints:
        - endpoint:
            address:
              socket_address:
                address: palm-0.palm
                port_value: 50051
    connect_timeout: 1s
    typed_extension_protocol_options: *id003
    transport_socket: *id004
  - name: palm-1
    type: STRICT_DNS
    load_assignment:
      cluster_name: palm-1
      endpoints:
      - lb_endpoints:
        - endpoint:
            address:
              socket_address:
                address: palm-1.palm
                port_value: 50051
    connect_timeout: 1s
    typed_extension_protocol_options: *id003
    transport_socket: *id004
overload_manager:
  resource_monitors:
  - name: envoy.resource_monitors.global_downstream_max_connections
    typed_config:
      '@type': type.googleapis.com/envoy.extensions.resource_monitors.downstream_connections.v3.DownstreamConnectionsConfig
      max_active_downstream_connections: 10000
