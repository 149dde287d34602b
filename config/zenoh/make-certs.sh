#!/bin/sh
# Make a throwaway certificate authority, TLS certificates and a zenoh password dictionary
# for bearing-slam's secured zenoh configurations (config/zenoh/*.json5, docs/security.md).
#
#   config/zenoh/make-certs.sh OUTDIR [HOSTNAME-OR-IP ...]
#
# Writes into OUTDIR (created, mode 0700):
#   ca.pem, ca-key.pem                   the CA (keep ca-key.pem OFF the vehicle in real use)
#   service.pem, service-key.pem         CN=bslam-service: the service's listening (server)
#                                        certificate, also usable as a client certificate when
#                                        the service connects to a router
#   vehicle.pem, vehicle-key.pem         CN=bslam-vehicle: the vehicle's own publishers (IMU,
#                                        camera, odometry drivers)
#   viewer.pem, viewer-key.pem           CN=bslam-viewer: read-only tools (echo, demo, health)
#   passwords.txt                        zenoh usrpwd dictionary: bslam-service, bslam-vehicle,
#                                        bslam-viewer with fresh random passwords (user:password)
#   <user>.password                      each password alone, for the client-side configs
#
# The service certificate's subjectAltName is DNS:localhost, IP:127.0.0.1 plus every extra
# argument (names and IPv4/IPv6 addresses the service is reached by). Keys are EC P-256, PKCS#8,
# unencrypted (zenoh reads them unencrypted); validity BSLAM_CERT_DAYS (default 30) days.
# Certificates are X.509 v3 with the extensions rustls/webpki requires (a v1 certificate made
# by `openssl x509 -req` without extensions is refused by zenoh; client certificates need
# extendedKeyUsage=clientAuth). Nothing here is meant to be committed: generate per deployment
# (or per test run) and mount OUTDIR read-only at /etc/bslam/zenoh.
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUTDIR [HOSTNAME-OR-IP ...]" >&2
    exit 2
fi
out=$1
shift
days=${BSLAM_CERT_DAYS:-30}
command -v openssl >/dev/null 2>&1 || { echo "$0: openssl not found" >&2; exit 1; }

umask 077
mkdir -p "$out"
chmod 700 "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    case $name in
        *[!0-9.]*) case $name in *:*) san="$san,IP:$name" ;; *) san="$san,DNS:$name" ;; esac ;;
        *) san="$san,IP:$name" ;;
    esac
done

keygen() {  # keygen FILE
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

keygen "$out/ca-key.pem"
openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$days" \
    -subj "/CN=bslam throwaway CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$out/ca.pem"

leaf() {  # leaf NAME CN EXTENDED-KEY-USAGE SUBJECT-ALT-NAME
    keygen "$out/$1-key.pem"
    openssl req -new -key "$out/$1-key.pem" -subj "/CN=$2" -out "$tmp/$1.csr"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature,keyEncipherment"
        echo "extendedKeyUsage=$3"
        echo "subjectAltName=$4"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
    } >"$tmp/$1.ext"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -set_serial "0x$(openssl rand -hex 12)" -sha256 -days "$days" \
        -extfile "$tmp/$1.ext" -out "$out/$1.pem" 2>/dev/null
}

leaf service bslam-service serverAuth,clientAuth "$san"
leaf vehicle bslam-vehicle clientAuth "DNS:bslam-vehicle"
leaf viewer bslam-viewer clientAuth "DNS:bslam-viewer"

: >"$out/passwords.txt"
for user in bslam-service bslam-vehicle bslam-viewer; do
    pw=$(openssl rand -hex 16)
    printf '%s:%s\n' "$user" "$pw" >>"$out/passwords.txt"
    printf '%s\n' "$pw" >"$out/$user.password"
done

chmod 600 "$out"/*
chmod 644 "$out/ca.pem" "$out/service.pem" "$out/vehicle.pem" "$out/viewer.pem"
echo "wrote CA, certificates (service SAN $san) and passwords.txt to $out" >&2
