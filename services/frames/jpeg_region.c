/* A box of a baseline JPEG decoded to BGR by libjpeg-turbo's partial decompression (loaded by jpeg_region.py):
 * jpeg_crop_scanline cuts the columns, jpeg_skip_scanlines passes the rows above (entropy-decoded only,
 * no inverse DCT or colour conversion), and decoding stops after the box's last row. Built by `make`. */
#include <setjmp.h>
#include <stdio.h>
#include <string.h>
#include <jpeglib.h>

struct region_error {
    struct jpeg_error_mgr pub;
    jmp_buf jump;
    char *message;
    size_t message_size;
};

static void region_error_exit(j_common_ptr cinfo) {
    struct region_error *err = (struct region_error *)cinfo->err;
    char text[JMSG_LENGTH_MAX];
    (*cinfo->err->format_message)(cinfo, text);
    snprintf(err->message, err->message_size, "%s", text);
    longjmp(err->jump, 1);
}

static void region_warning(j_common_ptr cinfo, int level) {
    /* a warning (level -1: corrupt data, e.g. a truncated file) ends the decode like an error */
    if (level < 0) region_error_exit(cinfo);
}

/* The box [x0, x0 + *width) x [y0, y0 + height) into out (rows of out_stride bytes, BGR).
 * *x_start and *width come back as the decoded columns (x_start aligned down to an iMCU column,
 * width grown to cover the box). Returns 0, or -1 with the reason in message. */
int lmuav_jpeg_region(const unsigned char *data, unsigned long size, unsigned int *x_start,
                      unsigned int *width, unsigned int y0, unsigned int height,
                      unsigned char *out, unsigned long out_stride, unsigned long out_rows,
                      char *message, unsigned long message_size) {
    struct jpeg_decompress_struct cinfo;
    struct region_error err;
    cinfo.err = jpeg_std_error(&err.pub);
    err.pub.error_exit = region_error_exit;
    err.pub.emit_message = region_warning;
    err.message = message;
    err.message_size = message_size;
    if (setjmp(err.jump))
        goto refuse;  /* libjpeg's error (region_error_exit wrote the message) */
    jpeg_create_decompress(&cinfo);
    jpeg_mem_src(&cinfo, data, size);
    jpeg_read_header(&cinfo, TRUE);
    if (cinfo.progressive_mode) {
        snprintf(message, message_size, "progressive JPEG");
        goto refuse;
    }
    cinfo.out_color_space = JCS_EXT_BGR;
    jpeg_start_decompress(&cinfo);
    if (y0 + height > cinfo.output_height || *x_start + *width > cinfo.output_width) {
        snprintf(message, message_size, "box outside the %ux%u image", cinfo.output_width, cinfo.output_height);
        goto refuse;
    }
    jpeg_crop_scanline(&cinfo, x_start, width);
    if ((unsigned long)*width * 3 > out_stride || height > out_rows) {
        snprintf(message, message_size, "output buffer too small for %u columns", *width);
        goto refuse;
    }
    if (y0 > 0 && jpeg_skip_scanlines(&cinfo, y0) != y0) {
        snprintf(message, message_size, "could not skip to row %u", y0);
        goto refuse;
    }
    for (unsigned int row = 0; row < height;) {
        JSAMPROW line = out + (unsigned long)row * out_stride;
        JDIMENSION got = jpeg_read_scanlines(&cinfo, &line, 1);
        if (got == 0) {
            snprintf(message, message_size, "no data at row %u", y0 + row);
            goto refuse;
        }
        row += got;
    }
    jpeg_destroy_decompress(&cinfo);  /* also ends the decompression the rows below the box leave open */
    return 0;
refuse:
    jpeg_destroy_decompress(&cinfo);
    return -1;
}
