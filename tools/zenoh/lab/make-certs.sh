#!/bin/sh
# The lab's TLS certificates for the Zenoh router (docs/deployment.md): a lab CA and the router's
# certificate signed by it, for the router's DNS name and, optionally, its IP address.
#   tools/zenoh/lab/make-certs.sh /etc/piezod/zenoh router.lab.example [192.168.10.2]
# Writes lab-ca.crt (give it to every host), lab-ca.key (keep it off the lab network), router.crt
# and router.key (the router's host only; mode 600). EC P-256 keys; valid for DAYS (default 825).
set -eu
OUT=${1:?usage: make-certs.sh OUT_DIR ROUTER_DNS_NAME [ROUTER_IP]}
NAME=${2:?usage: make-certs.sh OUT_DIR ROUTER_DNS_NAME [ROUTER_IP]}
IP=${3:-}
DAYS=${DAYS:-825}
mkdir -p "$OUT"
umask 077
SAN="DNS:$NAME"
[ -n "$IP" ] && SAN="$SAN,IP:$IP"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$DAYS" \
  -subj "/CN=piezod lab CA" -keyout "$OUT/lab-ca.key" -out "$OUT/lab-ca.crt" 2>/dev/null
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$NAME" \
  -keyout "$OUT/router.key" -out "$OUT/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n' \
  "$SAN" > "$OUT/router.ext"
openssl x509 -req -in "$OUT/router.csr" -CA "$OUT/lab-ca.crt" -CAkey "$OUT/lab-ca.key" -CAcreateserial \
  -days "$DAYS" -extfile "$OUT/router.ext" -out "$OUT/router.crt" 2>/dev/null
rm -f "$OUT/router.csr" "$OUT/router.ext" "$OUT/lab-ca.srl"
chmod 644 "$OUT/lab-ca.crt" "$OUT/router.crt"
echo "$OUT: lab-ca.crt lab-ca.key router.crt router.key (router: $SAN)"
