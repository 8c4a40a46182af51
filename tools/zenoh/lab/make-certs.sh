#!/bin/sh
# The lab's TLS certificates for the Zenoh router (docs/deployment.md): a lab CA and the router's
# certificate signed by it, for the router's DNS name and, optionally, its IP address.
#   tools/zenoh/lab/make-certs.sh /etc/piezod/zenoh router.lab.example [192.168.10.2]
# Writes lab-ca.crt (give it to every host), lab-ca.key (keep it off the lab network), router.crt
# and router.key (the router's host only; mode 600). EC P-256 keys; valid for DAYS (default 825).
# An OUT_DIR that already holds lab-ca.crt and lab-ca.key keeps that CA: the new certificates are
# signed by it (so a certificate can be added without handing every host a new CA).
# SERVER=daemon names the server's files daemon.crt/daemon.key instead (tools/zenoh/tls-peer.json5:
# the daemon itself is the TLS listener). CLIENTS="operator viewer" also writes a client
# certificate for each name — NAME.crt, NAME.key, common name NAME, for client authentication only
# — which tls-peer.json5's access control knows its users by.
set -eu
OUT=${1:?usage: make-certs.sh OUT_DIR SERVER_DNS_NAME [SERVER_IP]}
NAME=${2:?usage: make-certs.sh OUT_DIR SERVER_DNS_NAME [SERVER_IP]}
IP=${3:-}
DAYS=${DAYS:-825}
SERVER=${SERVER:-router}
CLIENTS=${CLIENTS:-}
mkdir -p "$OUT"
umask 077
SAN="DNS:$NAME"
[ -n "$IP" ] && SAN="$SAN,IP:$IP"
if [ ! -f "$OUT/lab-ca.crt" ] || [ ! -f "$OUT/lab-ca.key" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$DAYS" \
    -subj "/CN=piezod lab CA" -keyout "$OUT/lab-ca.key" -out "$OUT/lab-ca.crt" 2>/dev/null
fi

# sign FILE_STEM COMMON_NAME EXTENSIONS: FILE_STEM.key and FILE_STEM.crt, signed by the lab CA
sign() {
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
    -keyout "$OUT/$1.key" -out "$OUT/$1.csr" 2>/dev/null
  printf '%s\n' "$3" > "$OUT/$1.ext"
  openssl x509 -req -in "$OUT/$1.csr" -CA "$OUT/lab-ca.crt" -CAkey "$OUT/lab-ca.key" -CAcreateserial \
    -days "$DAYS" -extfile "$OUT/$1.ext" -out "$OUT/$1.crt" 2>/dev/null
  rm -f "$OUT/$1.csr" "$OUT/$1.ext"
  chmod 644 "$OUT/$1.crt"
}

sign "$SERVER" "$NAME" "$(printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth' "$SAN")"
for c in $CLIENTS; do
  sign "$c" "$c" "$(printf 'basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth')"
done
rm -f "$OUT/lab-ca.srl"
chmod 644 "$OUT/lab-ca.crt"
echo "$OUT: lab-ca.crt lab-ca.key $SERVER.crt $SERVER.key ($SERVER: $SAN)${CLIENTS:+; clients: $CLIENTS}"
